//! One row per localized query, and the `results.csv` format shared with the baselines
//! (`tools/baselines/colmap_sift.py` writes the same columns, so its file merges as is).

use std::fmt::Write as _;
use std::path::Path;

use super::error::EvalError;

/// The columns of `results.csv`, in order.
pub const CSV_HEADER: [&str; 14] = [
    "method",
    "scene",
    "condition",
    "query",
    "status",
    "inliers",
    "position_error_m",
    "rotation_error_deg",
    "features_ms",
    "global_ms",
    "covis_ms",
    "local_ms",
    "pnp_ms",
    "total_ms",
];

/// The status of a query that produced an accepted pose; only such queries count in recall.
pub const STATUS_LOCALIZED: &str = "localized";

/// Median-able wall time per stage in milliseconds (the paper's Table 5 columns).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub features_ms: f64,
    pub global_ms: f64,
    pub covis_ms: f64,
    /// 2D-3D matching.
    pub local_ms: f64,
    pub pnp_ms: f64,
    pub total_ms: f64,
}

impl From<hfloc_runtime::localizer::StageTimings> for Timings {
    fn from(t: hfloc_runtime::localizer::StageTimings) -> Self {
        Self {
            features_ms: t.features_ms,
            global_ms: t.global_ms,
            covis_ms: t.covis_ms,
            local_ms: t.matching_ms,
            pnp_ms: t.pnp_ms,
            total_ms: t.total_ms(),
        }
    }
}

/// One query of one method under one condition.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryRecord {
    pub method: String,
    pub scene: String,
    /// `day` or `night` (free text for baselines).
    pub condition: String,
    pub query: String,
    /// `localized`, `coarse` (retrieval only: the best prior's pose) or `failed`.
    pub status: String,
    pub inliers: usize,
    /// Camera-centre distance to the ground truth; `None` when no pose was produced.
    pub position_error_m: Option<f64>,
    pub rotation_error_deg: Option<f64>,
    pub timings: Timings,
}

impl QueryRecord {
    pub fn is_localized(&self) -> bool {
        self.status == STATUS_LOCALIZED
    }
}

/// A field as CSV writes it: quoted only when it holds a comma, quote or line break.
fn field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

/// `None` is an empty field; numbers use the shortest text that reads back exactly.
fn number(value: Option<f64>) -> String {
    value.map(|v| v.to_string()).unwrap_or_default()
}

/// The whole file, header included.
pub fn render_csv(records: &[QueryRecord]) -> String {
    let mut out = CSV_HEADER.join(",");
    out.push('\n');
    for r in records {
        let t = &r.timings;
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            field(&r.method),
            field(&r.scene),
            field(&r.condition),
            field(&r.query),
            field(&r.status),
            r.inliers,
            number(r.position_error_m),
            number(r.rotation_error_deg),
            t.features_ms,
            t.global_ms,
            t.covis_ms,
            t.local_ms,
            t.pnp_ms,
            t.total_ms
        );
    }
    out
}

pub fn write_csv(path: &Path, records: &[QueryRecord]) -> Result<(), EvalError> {
    hfloc_map::atomic::write_atomically(path, render_csv(records).as_bytes())
        .map_err(|e| EvalError::io(e.path, e.source))
}

/// Splits one CSV line, honouring double quotes (`""` inside quotes is a quote).
fn split_line(line: &str) -> Result<Vec<String>, String> {
    let mut fields = Vec::new();
    let mut current = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                current.push('"');
                chars.next();
            }
            (true, '"') => quoted = false,
            (false, '"') if current.is_empty() => quoted = true,
            (false, ',') => fields.push(std::mem::take(&mut current)),
            (_, c) => current.push(c),
        }
    }
    if quoted {
        return Err("unterminated quoted field".into());
    }
    fields.push(current);
    Ok(fields)
}

/// Parses a `results.csv`; the header must list exactly [`CSV_HEADER`].
pub fn parse_csv(path: &Path, text: &str) -> Result<Vec<QueryRecord>, EvalError> {
    let bad = |line: usize, message: String| EvalError::Csv {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(bad(
            1,
            "empty file: expected the header ".to_owned() + &CSV_HEADER.join(","),
        ));
    };
    let header = split_line(header.trim_end()).map_err(|m| bad(1, m))?;
    if header.iter().map(String::as_str).ne(CSV_HEADER) {
        return Err(bad(
            1,
            format!(
                "header is {:?}, expected {}",
                header.join(","),
                CSV_HEADER.join(",")
            ),
        ));
    }
    let mut records = Vec::new();
    for (index, line) in lines {
        let n = index + 1;
        let f = split_line(line.trim_end()).map_err(|m| bad(n, m))?;
        if f.len() != CSV_HEADER.len() {
            return Err(bad(
                n,
                format!("{} fields, expected {}", f.len(), CSV_HEADER.len()),
            ));
        }
        let float = |i: usize| -> Result<f64, EvalError> {
            f[i].trim()
                .parse::<f64>()
                .map_err(|e| bad(n, format!("{} {:?}: {e}", CSV_HEADER[i], f[i])))
        };
        let optional = |i: usize| -> Result<Option<f64>, EvalError> {
            let text = f[i].trim();
            if text.is_empty() || text.eq_ignore_ascii_case("nan") {
                Ok(None)
            } else {
                float(i).map(Some)
            }
        };
        records.push(QueryRecord {
            method: f[0].clone(),
            scene: f[1].clone(),
            condition: f[2].clone(),
            query: f[3].clone(),
            status: f[4].clone(),
            inliers: f[5]
                .trim()
                .parse()
                .map_err(|e| bad(n, format!("inliers {:?}: {e}", f[5])))?,
            position_error_m: optional(6)?,
            rotation_error_deg: optional(7)?,
            timings: Timings {
                features_ms: float(8)?,
                global_ms: float(9)?,
                covis_ms: float(10)?,
                local_ms: float(11)?,
                pnp_ms: float(12)?,
                total_ms: float(13)?,
            },
        });
    }
    Ok(records)
}

pub fn read_csv(path: &Path) -> Result<Vec<QueryRecord>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    parse_csv(path, &text)
}
