//! COLMAP's text encoding: whitespace-separated fields, `#` comment lines.

use std::collections::BTreeMap;
use std::path::Path;
use std::str::FromStr;

use super::{
    ColmapCamera, ColmapError, ColmapImage, ColmapPoint3D, Keypoint, Location, Problem,
    camera_model_by_name,
};

fn read_text(path: &Path) -> Result<String, ColmapError> {
    std::fs::read_to_string(path).map_err(|e| ColmapError::io(path, e))
}

/// Lines that carry records: not empty, not comments; with their 1-based line numbers.
fn record_lines(content: &str) -> impl Iterator<Item = (usize, &str)> {
    content
        .lines()
        .enumerate()
        .map(|(index, line)| (index + 1, line.trim()))
        .filter(|(_, line)| !line.is_empty() && !line.starts_with('#'))
}

/// Parses one field, naming it in the error.
struct FieldParser<'a> {
    file: &'a Path,
    line: usize,
}

impl FieldParser<'_> {
    fn error(&self, problem: Problem) -> ColmapError {
        ColmapError::invalid(self.file, Location::Line(self.line), problem)
    }

    fn parse<T: FromStr>(
        &self,
        field: &'static str,
        text: &str,
        expected: &'static str,
    ) -> Result<T, ColmapError> {
        text.parse::<T>().map_err(|_| {
            self.error(Problem::BadNumber {
                field,
                text: text.to_owned(),
                expected,
            })
        })
    }

    fn id(&self, field: &'static str, text: &str) -> Result<u32, ColmapError> {
        self.parse(field, text, "32-bit unsigned integer")
    }

    /// A real number; NaN and infinities are refused because no pose or intrinsic may be one.
    fn real(&self, field: &'static str, text: &str) -> Result<f64, ColmapError> {
        let value: f64 = self.parse(field, text, "finite real number")?;
        if value.is_finite() {
            Ok(value)
        } else {
            Err(self.error(Problem::BadNumber {
                field,
                text: text.to_owned(),
                expected: "finite real number",
            }))
        }
    }
}

/// Reads `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`.
pub fn read_cameras_txt(
    path: impl AsRef<Path>,
) -> Result<BTreeMap<u32, ColmapCamera>, ColmapError> {
    let path = path.as_ref();
    let content = read_text(path)?;
    let mut cameras = BTreeMap::new();
    for (line, text) in record_lines(&content) {
        let camera = parse_camera_line(text, path, line)?;
        let id = camera.id;
        if cameras.insert(id, camera).is_some() {
            return Err(ColmapError::invalid(
                path,
                Location::Line(line),
                Problem::DuplicateId {
                    what: "camera",
                    id: u64::from(id),
                },
            ));
        }
    }
    Ok(cameras)
}

/// Parses one `cameras.txt` record, `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]` (also what a board
/// config's `cameras_txt_line` holds); `file` and `line` name it in errors. The one parser of
/// that line in the workspace.
pub fn parse_camera_line(
    text: &str,
    file: &Path,
    line: usize,
) -> Result<ColmapCamera, ColmapError> {
    let p = FieldParser { file, line };
    let fields: Vec<&str> = text.split_whitespace().collect();
    if fields.len() < 4 {
        return Err(p.error(Problem::WrongFieldCount {
            what: "camera",
            expected: "at least 4 (CAMERA_ID MODEL WIDTH HEIGHT PARAMS[])".into(),
            found: fields.len(),
        }));
    }
    let id = p.id("CAMERA_ID", fields[0])?;
    let model = camera_model_by_name(fields[1]).ok_or_else(|| {
        p.error(Problem::UnknownModel {
            model: fields[1].to_owned(),
        })
    })?;
    let size = |field: &'static str, text: &str| -> Result<u32, ColmapError> {
        match text.parse::<u32>() {
            Ok(value) if value > 0 => Ok(value),
            _ => Err(p.error(Problem::BadNumber {
                field,
                text: text.to_owned(),
                expected: "positive 32-bit integer",
            })),
        }
    };
    let width = size("WIDTH", fields[2])?;
    let height = size("HEIGHT", fields[3])?;
    let param_fields = &fields[4..];
    if param_fields.len() != model.num_params {
        return Err(p.error(Problem::WrongFieldCount {
            what: "camera parameters",
            expected: format!(
                "{} for {} ({})",
                model.num_params, model.name, model.param_names
            ),
            found: param_fields.len(),
        }));
    }
    let params = param_fields
        .iter()
        .map(|f| p.real("PARAMS", f))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(ColmapCamera {
        id,
        model: model.name.to_owned(),
        width,
        height,
        params,
    })
}

/// Reads `images.txt`: each record is two lines, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`
/// then `POINTS2D[] as (X, Y, POINT3D_ID)`. As in COLMAP's reader, the line after an image line
/// is always its points line, even when empty, and a file may end without the last one. The
/// name is the rest of the image line, so names containing spaces survive.
pub fn read_images_txt(path: impl AsRef<Path>) -> Result<Vec<ColmapImage>, ColmapError> {
    Ok(read_images_txt_located(path.as_ref())?
        .into_iter()
        .map(|(image, _)| image)
        .collect())
}

/// [`read_images_txt`], keeping each image's line for cross-check errors.
pub(super) fn read_images_txt_located(
    path: &Path,
) -> Result<Vec<(ColmapImage, Location)>, ColmapError> {
    let content = read_text(path)?;
    let mut lines = content
        .lines()
        .enumerate()
        .map(|(index, line)| (index + 1, line.trim()));
    let mut images = Vec::new();
    while let Some((line, text)) = lines.next() {
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let p = FieldParser { file: path, line };
        let mut image = parse_image_line(&p, text)?;
        if let Some((points_line, points_text)) = lines.next() {
            let p = FieldParser {
                file: path,
                line: points_line,
            };
            image.points2d = parse_points2d_line(&p, points_text)?;
        }
        images.push((image, Location::Line(line)));
    }
    Ok(images)
}

fn parse_image_line(p: &FieldParser<'_>, text: &str) -> Result<ColmapImage, ColmapError> {
    // The name is the rest of the line after nine fields, so names containing spaces survive.
    let mut rest = text;
    let mut fields = [""; 9];
    for (count, slot) in fields.iter_mut().enumerate() {
        let trimmed = rest.trim_start();
        let end = trimmed.find(char::is_whitespace).unwrap_or(trimmed.len());
        if end == 0 {
            return Err(p.error(image_field_count(count)));
        }
        *slot = &trimmed[..end];
        rest = &trimmed[end..];
    }
    let name = rest.trim();
    if name.is_empty() {
        return Err(p.error(image_field_count(9)));
    }
    let names = ["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"];
    let mut pose = [0.0; 7];
    for ((value, field), name) in pose.iter_mut().zip(&fields[1..8]).zip(names) {
        *value = p.real(name, field)?;
    }
    Ok(ColmapImage {
        id: p.id("IMAGE_ID", fields[0])?,
        qvec: [pose[0], pose[1], pose[2], pose[3]],
        tvec: [pose[4], pose[5], pose[6]],
        camera_id: p.id("CAMERA_ID", fields[8])?,
        name: name.to_owned(),
        points2d: Vec::new(),
    })
}

fn image_field_count(found: usize) -> Problem {
    Problem::WrongFieldCount {
        what: "image",
        expected: "10 (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)".into(),
        found,
    }
}

fn parse_points2d_line(p: &FieldParser<'_>, text: &str) -> Result<Vec<Keypoint>, ColmapError> {
    let fields: Vec<&str> = text.split_whitespace().collect();
    if !fields.len().is_multiple_of(3) {
        return Err(p.error(Problem::WrongFieldCount {
            what: "keypoints",
            expected: "a multiple of 3 (X Y POINT3D_ID)".into(),
            found: fields.len(),
        }));
    }
    fields
        .chunks_exact(3)
        .map(|triple| {
            let x = p.real("X", triple[0])?;
            let y = p.real("Y", triple[1])?;
            let point3d_id = if triple[2] == "-1" {
                None
            } else {
                Some(p.parse("POINT3D_ID", triple[2], "64-bit unsigned integer or -1")?)
            };
            Ok(([x, y], point3d_id))
        })
        .collect()
}

/// Reads `points3D.txt`: `POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)`.
pub fn read_points3d_txt(path: impl AsRef<Path>) -> Result<Vec<ColmapPoint3D>, ColmapError> {
    Ok(read_points3d_txt_located(path.as_ref())?
        .into_iter()
        .map(|(point, _)| point)
        .collect())
}

/// [`read_points3d_txt`], keeping each point's line for cross-check errors.
pub(super) fn read_points3d_txt_located(
    path: &Path,
) -> Result<Vec<(ColmapPoint3D, Location)>, ColmapError> {
    let content = read_text(path)?;
    let mut points = Vec::new();
    for (line, text) in record_lines(&content) {
        let p = FieldParser { file: path, line };
        let fields: Vec<&str> = text.split_whitespace().collect();
        if fields.len() < 8 || !(fields.len() - 8).is_multiple_of(2) {
            return Err(p.error(Problem::WrongFieldCount {
                what: "3D point",
                expected: "8 plus 2 per track element (POINT3D_ID X Y Z R G B ERROR TRACK[])"
                    .into(),
                found: fields.len(),
            }));
        }
        let id = p.parse("POINT3D_ID", fields[0], "64-bit unsigned integer")?;
        let xyz = [
            p.real("X", fields[1])?,
            p.real("Y", fields[2])?,
            p.real("Z", fields[3])?,
        ];
        let rgb = [
            p.parse("R", fields[4], "colour byte (0-255)")?,
            p.parse("G", fields[5], "colour byte (0-255)")?,
            p.parse("B", fields[6], "colour byte (0-255)")?,
        ];
        let error = p.real("ERROR", fields[7])?;
        let track = fields[8..]
            .chunks_exact(2)
            .map(|pair| {
                Ok((
                    p.id("IMAGE_ID", pair[0])?,
                    p.parse("POINT2D_IDX", pair[1], "32-bit unsigned integer")?,
                ))
            })
            .collect::<Result<Vec<_>, ColmapError>>()?;
        points.push((
            ColmapPoint3D {
                id,
                xyz,
                rgb,
                error,
                track,
            },
            Location::Line(line),
        ));
    }
    Ok(points)
}
