//! Support for the end-to-end tests in `tests/tests/`: they run the `hfmap` and `hfloc`
//! binaries as a user would, on the bundled scene `maps/fountain-P11` with the committed
//! student model, so they need nothing outside the repository.
//!
//! The binaries are another package's, so cargo's `CARGO_BIN_EXE_*` does not name them: they
//! are built here, once per test process, with `cargo build` into the very target folder and
//! profile the test executable came from (`<target>/<profile>/deps/<test>`), so a test never
//! runs a stale binary. `HFLOC_E2E_BIN_DIR` names a folder of already built binaries instead.

// Test support: a failed step is a failed test, with its message.
#![allow(clippy::panic)]

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use hfloc_core::pose::Pose;

/// Network input size of the test maps: the Raspberry Pi 4's, small enough for a fast suite.
pub const WIDTH: &str = "320";
pub const HEIGHT: &str = "240";
/// Keypoints per image of the test maps.
pub const MAX_KEYPOINTS: &str = "1000";

/// The repository root.
pub fn root() -> PathBuf {
    let manifest = hfloc_testkit::manifest_dir!();
    manifest
        .parent()
        .map_or_else(|| manifest.clone(), PathBuf::from)
}

/// The bundled scene.
pub fn scene() -> PathBuf {
    root().join("maps/fountain-P11")
}

/// The committed student model.
pub fn model() -> PathBuf {
    root().join("models/hfnet-fp32.onnx")
}

/// `<target>/<profile>` of the running test executable.
fn profile_dir() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
    exe.parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .ok_or_else(|| format!("{} is not in <target>/<profile>/deps", exe.display()))
}

fn build_binaries() -> Result<PathBuf, String> {
    if let Some(dir) = std::env::var_os("HFLOC_E2E_BIN_DIR") {
        return Ok(PathBuf::from(dir));
    }
    let profile_dir = profile_dir()?;
    let profile = match profile_dir.file_name().and_then(OsStr::to_str) {
        Some("debug") => "dev".to_owned(),
        Some(name) => name.to_owned(),
        None => return Err(format!("{} has no profile name", profile_dir.display())),
    };
    let mut target_dir = profile_dir
        .parent()
        .ok_or_else(|| format!("{} has no parent", profile_dir.display()))?
        .to_path_buf();
    let mut command = Command::new(std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into()));
    command.current_dir(root()).args([
        "build",
        "--quiet",
        "-p",
        "hfloc",
        "-p",
        "hfmap",
        "--bins",
        "--profile",
        &profile,
    ]);
    // `<target>/<triple>/<profile>` when built with --target: the triple folder has no
    // CACHEDIR.TAG, the target folder does.
    if !target_dir.join("CACHEDIR.TAG").is_file()
        && let (Some(triple), Some(parent)) = (
            target_dir.file_name().map(OsStr::to_os_string),
            target_dir.parent().map(Path::to_path_buf),
        )
    {
        command.arg("--target").arg(triple);
        target_dir = parent;
    }
    let status = command
        .env("CARGO_TARGET_DIR", &target_dir)
        .status()
        .map_err(|e| format!("running cargo build: {e}"))?;
    if !status.success() {
        return Err(format!("cargo build of hfloc and hfmap failed: {status}"));
    }
    Ok(profile_dir)
}

/// Path of the built binary `name` (`hfloc` or `hfmap`).
pub fn binary(name: &str) -> PathBuf {
    static DIR: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match DIR.get_or_init(build_binaries) {
        Ok(dir) => dir.join(name),
        Err(error) => panic!("cannot build the binaries under test: {error}"),
    }
}

/// What a run of a binary left.
#[derive(Debug)]
pub struct Outcome {
    /// Exit code; `None` when killed by a signal.
    pub code: Option<i32>,
    pub stdout: String,
    pub stderr: String,
}

impl Outcome {
    /// Panics with the run's output unless it exited with `code`.
    pub fn expect_code(&self, code: i32) -> &Self {
        assert_eq!(
            self.code,
            Some(code),
            "expected exit code {code}\n--- stdout\n{}\n--- stderr\n{}",
            self.stdout,
            self.stderr
        );
        self
    }
}

/// Runs `binary` (see [`binary`]) with `args` in the repository root.
pub fn run<I, S>(name: &str, args: I) -> Outcome
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let output = Command::new(binary(name))
        .current_dir(root())
        .args(args)
        .env("RUST_LOG", "info")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {name}: {e}"));
    Outcome {
        code: output.status.code(),
        stdout: String::from_utf8_lossy(&output.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&output.stderr).into_owned(),
    }
}

/// A map of the bundled scene built by `hfmap build`, shared by every test of a process.
#[derive(Debug)]
pub struct SceneMap {
    _dir: tempfile::TempDir,
    pub path: PathBuf,
}

/// The scene's map at [`WIDTH`]x[`HEIGHT`], built once.
pub fn scene_map() -> &'static SceneMap {
    static MAP: OnceLock<SceneMap> = OnceLock::new();
    MAP.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("tempdir: {e}"));
        let path = dir.path().join("fountain-P11.hfmap");
        run(
            "hfmap",
            [
                OsStr::new("build"),
                OsStr::new("--dataset"),
                scene().as_os_str(),
                OsStr::new("--model"),
                model().as_os_str(),
                OsStr::new("--width"),
                OsStr::new(WIDTH),
                OsStr::new("--height"),
                OsStr::new(HEIGHT),
                OsStr::new("--max-keypoints"),
                OsStr::new(MAX_KEYPOINTS),
                OsStr::new("--no-progress"),
                OsStr::new("--out"),
                path.as_os_str(),
            ],
        )
        .expect_code(0);
        SceneMap { _dir: dir, path }
    })
}

/// `NAME QW QX QY QZ TX TY TZ` lines of a poses file.
pub fn read_poses(path: &Path) -> Vec<(String, Pose)> {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    text.lines()
        .map(|line| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [name, numbers @ ..] = fields.as_slice() else {
                panic!("empty line in {}", path.display());
            };
            let v: Vec<f64> = numbers
                .iter()
                .map(|n| n.parse().unwrap_or_else(|e| panic!("{line}: {e}")))
                .collect();
            let [qw, qx, qy, qz, tx, ty, tz] = v.as_slice() else {
                panic!("{line}: expected 7 numbers");
            };
            let pose = Pose::from_colmap([*qw, *qx, *qy, *qz], [*tx, *ty, *tz])
                .unwrap_or_else(|e| panic!("{line}: {e}"));
            ((*name).to_owned(), pose)
        })
        .collect()
}

/// The scene's ground-truth pose of image `name`.
pub fn ground_truth(name: &str) -> Pose {
    static MODEL: OnceLock<hfloc_map::ColmapModel> = OnceLock::new();
    let model = MODEL.get_or_init(|| {
        hfloc_map::read_model(scene()).unwrap_or_else(|e| panic!("ground truth: {e}"))
    });
    let image = model
        .image_by_name(name)
        .unwrap_or_else(|| panic!("{name} has no ground truth"));
    Pose::from_colmap(image.qvec, image.tvec).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The scene's query names.
pub fn queries() -> Vec<String> {
    hfloc_map::read_name_list(scene().join("queries.txt"))
        .unwrap_or_else(|e| panic!("queries.txt: {e}"))
}
