//! Board configuration: `firmware-config/<board>.toml`.
//!
//! Every key is documented in `firmware-config/README.md`. Unknown keys are refused (a typo
//! must not silently fall back to a default), and every error names the dotted key it is
//! about, e.g. `` `camera.fps`: missing ``.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Duration;

use hfloc_camera::{Backoff, LoopConfig, PixelFormat, SinkTarget};
use serde::Deserialize;

use crate::plan::CameraIntrinsics;

/// Reads a string and parses it with the camera crate's own `FromStr`, so the TOML schema
/// and the command line accept exactly the same spellings.
fn parsed<'de, D, T>(deserializer: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: std::str::FromStr<Err = String>,
{
    let text = String::deserialize(deserializer)?;
    text.parse().map_err(serde::de::Error::custom)
}

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: `{key}`: {message}{}", line.map(|l| format!(" (line {l})")).unwrap_or_default())]
    Invalid {
        path: PathBuf,
        key: String,
        message: String,
        line: Option<usize>,
    },
    #[error("{path}: not valid TOML: {message}")]
    Syntax { path: PathBuf, message: String },
    #[error("`{key}`: {path} does not exist (paths are relative to the working directory)")]
    MissingFile { key: &'static str, path: PathBuf },
}

impl ConfigError {
    /// The dotted key the error is about, when it is about one.
    pub fn key(&self) -> Option<&str> {
        match self {
            Self::Invalid { key, .. } => Some(key),
            Self::MissingFile { key, .. } => Some(key),
            Self::Read { .. } | Self::Syntax { .. } => None,
        }
    }
}

fn default_buffers() -> u32 {
    4
}

fn default_timeout_ms() -> u64 {
    2000
}

/// `[camera]`: the V4L2 device and the mode to ask it for.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Device node, e.g. `/dev/video0`.
    pub device: PathBuf,
    /// `GREY`, `YUYV` or `MJPEG`.
    #[serde(deserialize_with = "parsed")]
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    /// Frames per second requested from the driver.
    pub fps: u32,
    /// Memory-mapped driver buffers (2..=32).
    #[serde(default = "default_buffers")]
    pub buffers: u32,
    /// A dequeue waiting longer than this counts as a camera timeout.
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: u64,
}

impl CameraConfig {
    /// What the V4L2 source asks the driver for.
    #[cfg(feature = "v4l2")]
    pub fn v4l2_options(&self) -> hfloc_camera::V4l2Options {
        hfloc_camera::V4l2Options {
            device: self.device.clone(),
            format: self.format,
            width: self.width,
            height: self.height,
            fps: self.fps,
            buffers: self.buffers,
            timeout: Duration::from_millis(self.timeout_ms),
        }
    }
}

/// `[intrinsics]`: exactly one of a COLMAP `cameras.txt` line or a `cameras.txt` file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsConfig {
    /// `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`, e.g. `1 PINHOLE 640 480 500 500 320 240`.
    pub cameras_txt_line: Option<String>,
    /// A COLMAP `cameras.txt`; its single camera, or the one `camera_id` names.
    pub cameras_file: Option<PathBuf>,
    pub camera_id: Option<u32>,
}

/// `[model]`: the ONNX networks.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Local-feature (or combined HF-Net) model.
    pub path: PathBuf,
    /// Separate global-descriptor model, when the local model has no global head.
    pub global_path: Option<PathBuf>,
    /// Network input size; frames are resized to it.
    pub input_width: u32,
    pub input_height: u32,
}

/// `[map]`: the compiled map image.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapConfig {
    pub path: PathBuf,
}

fn default_log_every_frames() -> u64 {
    100
}

fn default_backoff_initial_ms() -> u64 {
    100
}

fn default_backoff_max_ms() -> u64 {
    5000
}

/// `[runtime]`: threads, pinning, budget.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Inference threads.
    pub threads: usize,
    /// Linux CPU numbers the process is restricted to (the big cores); empty leaves it free.
    #[serde(default)]
    pub pin_cores: Vec<usize>,
    /// Per-frame budget: a frame that cannot start within this long of its capture is skipped.
    pub frame_budget_ms: u64,
    /// Statistics are logged once per this many frames.
    #[serde(default = "default_log_every_frames")]
    pub log_every_frames: u64,
    /// First wait before reopening a failed camera; doubles up to `backoff_max_ms`.
    #[serde(default = "default_backoff_initial_ms")]
    pub backoff_initial_ms: u64,
    #[serde(default = "default_backoff_max_ms")]
    pub backoff_max_ms: u64,
}

impl RuntimeConfig {
    pub fn frame_budget(&self) -> Duration {
        Duration::from_millis(self.frame_budget_ms)
    }

    /// The camera loop's settings.
    pub fn loop_config(&self) -> LoopConfig {
        LoopConfig {
            frame_budget: self.frame_budget(),
            log_every_frames: self.log_every_frames,
            backoff: Backoff {
                initial: Duration::from_millis(self.backoff_initial_ms),
                max: Duration::from_millis(self.backoff_max_ms),
            },
        }
    }
}

/// `[sink]`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SinkConfig {
    /// `stdout`, `file:PATH` or `udp:HOST:PORT`.
    #[serde(deserialize_with = "parsed")]
    pub target: SinkTarget,
}

fn default_true() -> bool {
    true
}

/// `[replay]` (optional): how `--source replay:<dir>` serves a folder.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Frames per second; defaults to `camera.fps`.
    pub rate_hz: Option<f64>,
    /// Start over after the last image.
    #[serde(default = "default_true")]
    pub looping: bool,
    /// Resize frames to this size; default is the images' own size.
    pub width: Option<u32>,
    pub height: Option<u32>,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            rate_hz: None,
            looping: true,
            width: None,
            height: None,
        }
    }
}

/// One board's configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardConfig {
    /// Human-readable board name, for logs.
    pub board: String,
    pub camera: CameraConfig,
    pub intrinsics: IntrinsicsConfig,
    pub model: ModelConfig,
    pub map: MapConfig,
    pub runtime: RuntimeConfig,
    pub sink: SinkConfig,
    #[serde(default)]
    pub replay: ReplayConfig,
}

impl BoardConfig {
    /// Reads and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates config text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let config: Self =
            toml::from_str(text).map_err(|error| describe_toml_error(text, origin, &error))?;
        config.validate(origin)?;
        Ok(config)
    }

    /// The intrinsics given inline, parsed; `None` when they come from `cameras_file`.
    pub fn inline_intrinsics(&self) -> Option<Result<CameraIntrinsics, String>> {
        self.intrinsics
            .cameras_txt_line
            .as_deref()
            .map(CameraIntrinsics::parse_line)
    }

    fn validate(&self, origin: &Path) -> Result<(), ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            path: origin.to_path_buf(),
            key: key.to_owned(),
            message,
            line: None,
        };
        let positive = |key: &str, value: u64| {
            if value == 0 {
                Err(invalid(key, "must be greater than 0".to_owned()))
            } else {
                Ok(())
            }
        };
        let camera = &self.camera;
        positive("camera.width", camera.width.into())?;
        positive("camera.height", camera.height.into())?;
        positive("camera.fps", camera.fps.into())?;
        positive("camera.timeout_ms", camera.timeout_ms)?;
        if !(2..=32).contains(&camera.buffers) {
            return Err(invalid(
                "camera.buffers",
                format!("{} is outside 2..=32", camera.buffers),
            ));
        }
        if camera.device.as_os_str().is_empty() {
            return Err(invalid("camera.device", "is empty".to_owned()));
        }

        match (
            &self.intrinsics.cameras_txt_line,
            &self.intrinsics.cameras_file,
        ) {
            (Some(_), Some(_)) => {
                return Err(invalid(
                    "intrinsics",
                    "give `cameras_txt_line` or `cameras_file`, not both".to_owned(),
                ));
            }
            (None, None) => {
                return Err(invalid(
                    "intrinsics",
                    "needs `cameras_txt_line` or `cameras_file`".to_owned(),
                ));
            }
            (Some(line), None) => {
                let intrinsics = CameraIntrinsics::parse_line(line)
                    .map_err(|message| invalid("intrinsics.cameras_txt_line", message))?;
                if (intrinsics.width, intrinsics.height) != (camera.width, camera.height) {
                    return Err(invalid(
                        "intrinsics.cameras_txt_line",
                        format!(
                            "is for {}x{} but camera.width x camera.height is {}x{}",
                            intrinsics.width, intrinsics.height, camera.width, camera.height
                        ),
                    ));
                }
                if self.intrinsics.camera_id.is_some() {
                    return Err(invalid(
                        "intrinsics.camera_id",
                        "only applies with `cameras_file`".to_owned(),
                    ));
                }
            }
            (None, Some(_)) => {}
        }

        positive("model.input_width", self.model.input_width.into())?;
        positive("model.input_height", self.model.input_height.into())?;

        let runtime = &self.runtime;
        positive("runtime.threads", runtime.threads as u64)?;
        positive("runtime.frame_budget_ms", runtime.frame_budget_ms)?;
        positive("runtime.log_every_frames", runtime.log_every_frames)?;
        positive("runtime.backoff_initial_ms", runtime.backoff_initial_ms)?;
        if runtime.backoff_max_ms < runtime.backoff_initial_ms {
            return Err(invalid(
                "runtime.backoff_max_ms",
                format!(
                    "{} is below runtime.backoff_initial_ms ({})",
                    runtime.backoff_max_ms, runtime.backoff_initial_ms
                ),
            ));
        }
        for (i, core) in runtime.pin_cores.iter().enumerate() {
            if runtime.pin_cores[..i].contains(core) {
                return Err(invalid(
                    "runtime.pin_cores",
                    format!("core {core} is listed twice"),
                ));
            }
        }

        if let Some(rate) = self.replay.rate_hz
            && !(rate.is_finite() && rate > 0.0)
        {
            return Err(invalid(
                "replay.rate_hz",
                format!("{rate} is not a positive number"),
            ));
        }
        match (self.replay.width, self.replay.height) {
            (Some(0), _) | (_, Some(0)) => {
                return Err(invalid(
                    "replay.width",
                    "replay size must be greater than 0".to_owned(),
                ));
            }
            (Some(_), None) | (None, Some(_)) => {
                return Err(invalid(
                    "replay.width",
                    "give both `width` and `height`, or neither".to_owned(),
                ));
            }
            _ => {}
        }
        Ok(())
    }
}

/// Turns toml's error into one naming the dotted key. toml points at the offending value
/// (wrong type, bad sink), key (unknown field) or table (missing field); the key is recovered
/// from that line and the table header above it.
fn describe_toml_error(text: &str, origin: &Path, error: &toml::de::Error) -> ConfigError {
    let message = error.message().trim().to_owned();
    let Some(span) = error.span() else {
        return ConfigError::Syntax {
            path: origin.to_path_buf(),
            message,
        };
    };
    let (line_number, table, key) = locate(text, &span);
    let missing = backticked_after(&message, "missing field");
    let unknown = backticked_after(&message, "unknown field");
    let dotted = |parts: &[&str]| {
        parts
            .iter()
            .filter(|p| !p.is_empty())
            .copied()
            .collect::<Vec<_>>()
            .join(".")
    };
    let full_key = match (missing, unknown, key) {
        // Missing fields are reported at the table that lacks them.
        (Some(field), _, _) => dotted(&[table.as_str(), field]),
        (_, Some(field), _) => dotted(&[table.as_str(), field]),
        (None, None, Some(key)) => dotted(&[table.as_str(), key.as_str()]),
        (None, None, None) if !table.is_empty() => table,
        (None, None, None) => {
            return ConfigError::Syntax {
                path: origin.to_path_buf(),
                message: error.to_string(),
            };
        }
    };
    let message = if missing.is_some() {
        "missing".to_owned()
    } else {
        message
    };
    ConfigError::Invalid {
        path: origin.to_path_buf(),
        key: full_key,
        message,
        line: Some(line_number),
    }
}

fn backticked_after<'m>(message: &'m str, prefix: &str) -> Option<&'m str> {
    let rest = message
        .strip_prefix(prefix)?
        .trim_start()
        .strip_prefix('`')?;
    rest.split_once('`').map(|(field, _)| field)
}

/// Line number (1-based), enclosing table (`camera`, or empty at top level) and key on that
/// line (`None` when the span is a table header) for a byte span of `text`.
fn locate(text: &str, span: &Range<usize>) -> (usize, String, Option<String>) {
    let start = span.start.min(text.len());
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_number = text[..line_start].matches('\n').count() + 1;
    let line_text = text[line_start..].lines().next().unwrap_or("").trim();
    let header_of = |line: &str| -> Option<String> {
        let line = line.trim();
        let name = line
            .strip_prefix('[')?
            .split(']')
            .next()?
            .trim()
            .trim_start_matches('[')
            .trim();
        Some(name.to_owned())
    };
    if let Some(table) = header_of(line_text) {
        return (line_number, table, None);
    }
    let table = text[..line_start]
        .lines()
        .rev()
        .find_map(header_of)
        .unwrap_or_default();
    let key = line_text
        .split_once('=')
        .map(|(key, _)| key.trim().trim_matches('"').to_owned());
    (line_number, table, key)
}

#[cfg(test)]
mod tests {
    use super::*;

    const VALID: &str = r#"
board = "test board"

[camera]
device = "/dev/video0"
format = "YUYV"
width = 640
height = 480
fps = 30

[intrinsics]
cameras_txt_line = "1 PINHOLE 640 480 500 500 320 240"

[model]
path = "models/hfnet-fp32.onnx"
input_width = 640
input_height = 480

[map]
path = "build/maps/fountain-P11.hfmap"

[runtime]
threads = 4
pin_cores = [0, 1, 2, 3]
frame_budget_ms = 50

[sink]
target = "stdout"
"#;

    fn parse(text: &str) -> Result<BoardConfig, ConfigError> {
        BoardConfig::parse(text, Path::new("board.toml"))
    }

    fn key_of(text: &str) -> (String, String) {
        let error = parse(text).unwrap_err();
        (
            error.key().unwrap_or("<none>").to_owned(),
            error.to_string(),
        )
    }

    #[test]
    fn valid_config_parses_with_defaults() {
        let config = parse(VALID).unwrap();
        assert_eq!(config.camera.format, PixelFormat::Yuyv);
        assert_eq!(config.camera.buffers, 4);
        assert_eq!(config.runtime.log_every_frames, 100);
        assert_eq!(config.sink.target, SinkTarget::Stdout);
        assert!(config.replay.looping);
        assert_eq!(config.runtime.frame_budget(), Duration::from_millis(50));
    }

    #[test]
    fn missing_key_is_named_with_its_table() {
        let (key, message) = key_of(&VALID.replace("fps = 30\n", ""));
        assert_eq!(key, "camera.fps", "{message}");
        assert!(message.contains("missing"), "{message}");
    }

    #[test]
    fn missing_table_is_named() {
        let (key, message) =
            key_of(&VALID.replace("[map]\npath = \"build/maps/fountain-P11.hfmap\"\n", ""));
        assert_eq!(key, "map", "{message}");
    }

    #[test]
    fn wrong_type_is_named() {
        let (key, message) = key_of(&VALID.replace("width = 640", "width = \"640\""));
        assert_eq!(key, "camera.width", "{message}");
        assert!(message.contains("line"), "{message}");
    }

    #[test]
    fn unknown_key_is_named() {
        let (key, message) = key_of(&VALID.replace("fps = 30", "fps = 30\nexposure = 10"));
        assert_eq!(key, "camera.exposure", "{message}");
        assert!(message.contains("unknown field"), "{message}");
    }

    #[test]
    fn unknown_top_level_key_is_named() {
        let (key, message) = key_of(&format!("colour = \"red\"\n{VALID}"));
        assert_eq!(key, "colour", "{message}");
    }

    #[test]
    fn bad_sink_string_is_named_and_explained() {
        let (key, message) =
            key_of(&VALID.replace("target = \"stdout\"", "target = \"tcp:1.2.3.4:5\""));
        assert_eq!(key, "sink.target", "{message}");
        assert!(message.contains("udp:HOST:PORT"), "{message}");
        let (key, message) =
            key_of(&VALID.replace("target = \"stdout\"", "target = \"udp:localhost\""));
        assert_eq!(key, "sink.target", "{message}");
    }

    #[test]
    fn unknown_pixel_format_is_named() {
        let (key, message) = key_of(&VALID.replace("\"YUYV\"", "\"RGB3\""));
        assert_eq!(key, "camera.format", "{message}");
        assert!(message.contains("GREY"), "{message}");
    }

    #[test]
    fn zero_values_are_refused_by_key() {
        assert_eq!(
            key_of(&VALID.replace("frame_budget_ms = 50", "frame_budget_ms = 0")).0,
            "runtime.frame_budget_ms"
        );
        assert_eq!(
            key_of(&VALID.replace("threads = 4", "threads = 0")).0,
            "runtime.threads"
        );
        assert_eq!(
            key_of(&VALID.replace("fps = 30", "fps = 0")).0,
            "camera.fps"
        );
    }

    #[test]
    fn intrinsics_must_match_the_camera_size() {
        let (key, message) = key_of(&VALID.replace("PINHOLE 640 480", "PINHOLE 1024 683"));
        assert_eq!(key, "intrinsics.cameras_txt_line");
        assert!(message.contains("1024x683"), "{message}");
    }

    #[test]
    fn intrinsics_need_exactly_one_source() {
        let both = VALID.replace(
            "[intrinsics]\n",
            "[intrinsics]\ncameras_file = \"cameras.txt\"\n",
        );
        assert_eq!(key_of(&both).0, "intrinsics");
        let neither = VALID.replace(
            "cameras_txt_line = \"1 PINHOLE 640 480 500 500 320 240\"\n",
            "",
        );
        assert_eq!(key_of(&neither).0, "intrinsics");
    }

    #[test]
    fn malformed_intrinsics_line_is_explained() {
        let (key, message) = key_of(&VALID.replace("500 500 320 240", "500 500 320"));
        assert_eq!(key, "intrinsics.cameras_txt_line");
        assert!(message.contains("expected 4 for PINHOLE"), "{message}");
    }

    #[test]
    fn duplicate_pinned_core_is_refused() {
        assert_eq!(
            key_of(&VALID.replace("[0, 1, 2, 3]", "[0, 1, 1]")).0,
            "runtime.pin_cores"
        );
    }

    #[test]
    fn invalid_toml_is_reported_with_its_position() {
        let error = parse("board = \n").unwrap_err();
        assert!(error.to_string().contains("line 1"), "{error}");
    }

    #[test]
    fn missing_config_file_names_the_path() {
        let error = BoardConfig::load(Path::new("/nonexistent/board.toml")).unwrap_err();
        assert!(
            error.to_string().contains("/nonexistent/board.toml"),
            "{error}"
        );
    }

    #[test]
    fn every_board_config_in_the_repository_parses() {
        let dir = hfloc_testkit::manifest_dir!().join("../../firmware-config");
        let mut boards = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|ext| ext == "toml") {
                let config = BoardConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
                assert!(
                    !config.runtime.pin_cores.is_empty(),
                    "{} pins no core",
                    path.display()
                );
                boards.push(config.board);
            }
        }
        assert!(boards.len() >= 4, "{boards:?}");
    }
}
