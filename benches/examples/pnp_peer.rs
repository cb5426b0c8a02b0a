//! Writes the PnP peer comparison's input and times our solver on it.
//!
//! `pnp_peer OUT_DIR [REPEAT]` writes `OUT_DIR/pnp-<outliers>.txt` for 30% and 70% outliers
//! (1,000 correspondences each, the `pnp` bench's scenes) and prints, per file, the median
//! time of P3P-RANSAC + refinement over REPEAT runs (default 50) as one line of
//! `file median_ms inliers iterations position_error_m rotation_error_deg`.
//! `benches/peers/pnp.py` runs OpenCV on the same files.
//!
//! File format (text): `camera PINHOLE width height fx fy cx cy`, `truth qw qx qy qz tx ty
//! tz` (world-to-camera), then one `u v X Y Z inlier` line per correspondence.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use hfloc_benches::{self as support, FixtureError, PnpScene};
use hfloc_core::camera::CameraModel;
use hfloc_core::ransac::{PnpRansac, PnpRansacConfig};

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> FixtureError + '_ {
    move |source| FixtureError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_scene(path: &Path, scene: &PnpScene) -> Result<(), FixtureError> {
    let CameraModel::Pinhole { fx, fy, cx, cy } = scene.camera.model else {
        return Err(FixtureError::Invalid(
            "the peer file format holds PINHOLE cameras only".into(),
        ));
    };
    let (q, t) = scene.truth.to_colmap();
    let mut text = format!(
        "camera PINHOLE {} {} {fx} {fy} {cx} {cy}\n",
        scene.camera.width, scene.camera.height
    );
    text.push_str(&format!(
        "truth {} {} {} {} {} {} {}\n",
        q[0], q[1], q[2], q[3], t[0], t[1], t[2]
    ));
    for ((k, p), inlier) in scene.keypoints.iter().zip(&scene.points).zip(&scene.inlier) {
        text.push_str(&format!(
            "{} {} {} {} {} {}\n",
            k[0],
            k[1],
            p[0],
            p[1],
            p[2],
            u8::from(*inlier)
        ));
    }
    std::fs::write(path, text).map_err(io_error(path))
}

fn main() -> Result<(), FixtureError> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .ok_or_else(|| FixtureError::Invalid("usage: pnp_peer OUT_DIR [REPEAT]".into()))?,
    );
    let repeat: usize = match args.next() {
        Some(r) => r
            .parse()
            .map_err(|_| FixtureError::Invalid(format!("REPEAT {r:?} is not a count")))?,
        None => 50,
    };
    std::fs::create_dir_all(&out).map_err(io_error(&out))?;
    let stdout = std::io::stdout();
    let mut stdout = stdout.lock();
    for outliers in [0.3, 0.7] {
        let scene = support::pnp_scene(1000, outliers, 42)?;
        let path = out.join(format!("pnp-{:.0}.txt", outliers * 100.0));
        write_scene(&path, &scene)?;
        // Times against what the peer gets: the keypoints and points as written (f32 text).
        let mut solver = PnpRansac::new(scene.keypoints.len(), PnpRansacConfig::default())
            .map_err(|e| FixtureError::Invalid(e.to_string()))?;
        let mut times = Vec::with_capacity(repeat);
        let mut last = None;
        for _ in 0..repeat.max(1) {
            let start = Instant::now();
            let estimate = solver.estimate(&scene.camera, &scene.keypoints, &scene.points);
            times.push(start.elapsed().as_secs_f64() * 1e3);
            last = Some(estimate.map_err(|e| FixtureError::Invalid(e.to_string()))?);
        }
        let estimate = last.ok_or_else(|| FixtureError::Invalid("no run".into()))?;
        writeln!(
            stdout,
            "{} {:.4} {} {} {:.5} {:.5}",
            path.display(),
            support::median(&mut times),
            estimate.num_inliers,
            estimate.iterations,
            estimate.pose.position_error(&scene.truth),
            estimate.pose.rotation_error_deg(&scene.truth),
        )
        .map_err(io_error(&path))?;
    }
    Ok(())
}
