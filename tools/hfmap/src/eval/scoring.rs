//! Pose errors, recall at thresholds and medians, as the HF-Net paper reports them.
//!
//! Conventions (also stated in `report.md`):
//! - position error: distance between the estimated and true camera centres (`-Rᵀt`), in the
//!   dataset's units (metres);
//! - rotation error: angle of `R_est · R_gtᵀ`, degrees;
//! - a query counts at a threshold when it was **localized** (an accepted PnP pose; a coarse
//!   retrieval-only pose or a failure never counts) and both errors are **at most** the
//!   threshold (inclusive: an error equal to the threshold counts);
//! - recall is over all queries of the group, failures included;
//! - medians are over localized queries (an even count takes the mean of the two middle
//!   values); the failure count is reported beside them.

use hfloc_core::pose::Pose;

use super::results::{QueryRecord, Timings};

/// A (position, rotation) recall threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Threshold {
    pub position_m: f64,
    pub rotation_deg: f64,
}

const fn threshold(position_m: f64, rotation_deg: f64) -> Threshold {
    Threshold {
        position_m,
        rotation_deg,
    }
}

/// The paper's thresholds for building-scale scenes (Strecha's fountain and Herz-Jesu).
pub const OUTDOOR_THRESHOLDS: [Threshold; 4] = [
    threshold(0.05, 0.5),
    threshold(0.25, 2.0),
    threshold(0.5, 5.0),
    threshold(5.0, 10.0),
];

/// Middlebury's objects are 10–20 cm across seen from about 0.6 m, some 50 times smaller than
/// the Strecha façades seen from 10–30 m: the position thresholds are divided by this factor
/// (1 mm, 5 mm, 10 mm, 100 mm), the angular ones kept.
pub const OBJECT_SCALE_DIVISOR: f64 = 50.0;

/// [`OUTDOOR_THRESHOLDS`] with positions divided by [`OBJECT_SCALE_DIVISOR`].
pub fn object_thresholds() -> [Threshold; 4] {
    OUTDOOR_THRESHOLDS.map(|t| threshold(t.position_m / OBJECT_SCALE_DIVISOR, t.rotation_deg))
}

/// `(position error, rotation error in degrees)` of `estimate` against `truth`.
pub fn pose_errors(estimate: &Pose, truth: &Pose) -> (f64, f64) {
    (
        estimate.position_error(truth),
        estimate.rotation_error_deg(truth),
    )
}

/// True when the query was localized and both errors are within `t` (inclusive).
pub fn within(record: &QueryRecord, t: &Threshold) -> bool {
    match (
        record.is_localized(),
        record.position_error_m,
        record.rotation_error_deg,
    ) {
        (true, Some(p), Some(r)) => p <= t.position_m && r <= t.rotation_deg,
        _ => false,
    }
}

/// Fraction of `records` within `t`; 0 for no records.
pub fn recall(records: &[&QueryRecord], t: &Threshold) -> f64 {
    if records.is_empty() {
        return 0.0;
    }
    records.iter().filter(|r| within(r, t)).count() as f64 / records.len() as f64
}

/// Median of the finite values (mean of the two middle ones for an even count); `None` when
/// there is none.
pub fn median(values: impl IntoIterator<Item = f64>) -> Option<f64> {
    let mut v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let mid = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[mid]
    } else {
        0.5 * (v[mid - 1] + v[mid])
    })
}

/// The numbers of one table cell group: one method, condition and scene (or all scenes).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub queries: usize,
    pub localized: usize,
    /// Queries without an accepted pose (coarse or failed).
    pub failures: usize,
    pub recall_outdoor: [f64; 4],
    pub recall_object: [f64; 4],
    pub median_position_m: Option<f64>,
    pub median_rotation_deg: Option<f64>,
    /// Per-stage medians over every query (failures spend time too).
    pub median_timings: Timings,
}

pub fn summarize(records: &[&QueryRecord]) -> Summary {
    let localized: Vec<&QueryRecord> = records
        .iter()
        .copied()
        .filter(|r| r.is_localized())
        .collect();
    let objects = object_thresholds();
    let timing =
        |f: fn(&Timings) -> f64| median(records.iter().map(|r| f(&r.timings))).unwrap_or(0.0);
    Summary {
        queries: records.len(),
        localized: localized.len(),
        failures: records.len() - localized.len(),
        recall_outdoor: OUTDOOR_THRESHOLDS.map(|t| recall(records, &t)),
        recall_object: objects.map(|t| recall(records, &t)),
        median_position_m: median(localized.iter().filter_map(|r| r.position_error_m)),
        median_rotation_deg: median(localized.iter().filter_map(|r| r.rotation_error_deg)),
        median_timings: Timings {
            features_ms: timing(|t| t.features_ms),
            global_ms: timing(|t| t.global_ms),
            covis_ms: timing(|t| t.covis_ms),
            local_ms: timing(|t| t.local_ms),
            pnp_ms: timing(|t| t.pnp_ms),
            total_ms: timing(|t| t.total_ms),
        },
    }
}
