//! From a board config and command-line overrides to a ready source and sink: what
//! `hfloc run --config <file> [--source ...] [--map ...] [--model ...] [--global-model ...]
//! [--frames N]` does before it builds the localizer and calls [`hfloc_camera::run_loop`].

use std::path::{Path, PathBuf};

use hfloc_camera::platform::{PinError, pin_current_thread};
use hfloc_camera::{
    FrameFormat, FrameSource, LoopConfig, PoseSink, ReplayOptions, ReplaySize, ReplaySource,
    SinkError, SinkTarget, SourceError, open_sink,
};

use crate::config::{BoardConfig, ConfigError};

/// A COLMAP camera: one `cameras.txt` line, `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`.
/// Feed it to `hfloc_core::camera::Camera::from_colmap(model, width, height, params)`, then
/// `resized_to(frame.width, frame.height)` when the frames are of another size.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraIntrinsics {
    pub camera_id: u32,
    pub model: String,
    pub width: u32,
    pub height: u32,
    pub params: Vec<f64>,
}

/// Models the localizer implements, with their parameter counts.
const CAMERA_MODELS: [(&str, usize); 5] = [
    ("SIMPLE_PINHOLE", 3),
    ("PINHOLE", 4),
    ("SIMPLE_RADIAL", 4),
    ("RADIAL", 5),
    ("OPENCV", 8),
];

impl CameraIntrinsics {
    /// Parses one `cameras.txt` line; the error says which field is wrong.
    pub fn parse_line(line: &str) -> Result<Self, String> {
        let fields: Vec<&str> = line.split_whitespace().collect();
        let [id, model, width, height, params @ ..] = fields.as_slice() else {
            return Err(format!(
                "`{line}` needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS..."
            ));
        };
        let camera_id = id
            .parse()
            .map_err(|_| format!("camera id `{id}` is not a number"))?;
        let width: u32 = width
            .parse()
            .map_err(|_| format!("width `{width}` is not a number"))?;
        let height: u32 = height
            .parse()
            .map_err(|_| format!("height `{height}` is not a number"))?;
        if width == 0 || height == 0 {
            return Err(format!("size {width}x{height} is empty"));
        }
        let Some(&(_, expected)) = CAMERA_MODELS.iter().find(|(name, _)| name == model) else {
            let known: Vec<&str> = CAMERA_MODELS.iter().map(|(name, _)| *name).collect();
            return Err(format!(
                "camera model `{model}` is not one of {}",
                known.join(", ")
            ));
        };
        if params.len() != expected {
            return Err(format!(
                "{model} takes {expected} parameters, the line has {}",
                params.len()
            ));
        }
        let params = params
            .iter()
            .map(|p| {
                p.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("parameter `{p}` is not a number"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            camera_id,
            model: (*model).to_owned(),
            width,
            height,
            params,
        })
    }

    /// Reads a COLMAP `cameras.txt`: its only camera, or the one with `camera_id`.
    pub fn from_cameras_file(path: &Path, camera_id: Option<u32>) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let mut cameras = Vec::new();
        for (index, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let camera = Self::parse_line(line)
                .map_err(|e| format!("{} line {}: {e}", path.display(), index + 1))?;
            cameras.push(camera);
        }
        match camera_id {
            Some(id) => cameras
                .into_iter()
                .find(|c| c.camera_id == id)
                .ok_or_else(|| format!("{} has no camera {id}", path.display())),
            None if cameras.len() == 1 => cameras
                .pop()
                .ok_or_else(|| format!("{} has no camera", path.display())),
            None => Err(format!(
                "{} has {} cameras; set intrinsics.camera_id to choose one",
                path.display(),
                cameras.len()
            )),
        }
    }

    /// The `cameras.txt` line.
    pub fn to_cameras_txt_line(&self) -> String {
        let params: Vec<String> = self.params.iter().map(f64::to_string).collect();
        format!(
            "{} {} {} {} {}",
            self.camera_id,
            self.model,
            self.width,
            self.height,
            params.join(" ")
        )
    }
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SourceSpec {
    /// The config's `camera.device`.
    Camera,
    /// Another V4L2 device node.
    V4l2(PathBuf),
    /// An image folder or list file.
    Replay(PathBuf),
}

impl std::str::FromStr for SourceSpec {
    type Err = String;

    /// `camera`, `v4l2:/dev/videoN` or `replay:<folder or list file>`.
    fn from_str(text: &str) -> Result<Self, String> {
        if text == "camera" {
            return Ok(Self::Camera);
        }
        let path = |rest: &str, what: &str| {
            if rest.is_empty() {
                Err(format!("`{text}` needs a {what}"))
            } else {
                Ok(PathBuf::from(rest))
            }
        };
        if let Some(rest) = text.strip_prefix("replay:") {
            return path(rest, "folder or list file").map(Self::Replay);
        }
        if let Some(rest) = text.strip_prefix("v4l2:") {
            return path(rest, "device path").map(Self::V4l2);
        }
        Err(format!(
            "`{text}` is not a source; use `camera`, `v4l2:/dev/videoN` or `replay:<dir>`"
        ))
    }
}

/// Command-line values that override the config.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunOverrides {
    pub source: Option<SourceSpec>,
    pub map: Option<PathBuf>,
    pub model: Option<PathBuf>,
    pub global_model: Option<PathBuf>,
    pub sink: Option<SinkTarget>,
    /// Stop after this many frames.
    pub frames: Option<u64>,
}

/// Why a run could not start.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("intrinsics: {0}")]
    Intrinsics(String),
    #[error("cannot open the frame source: {0}")]
    Source(#[from] SourceError),
    #[error("cannot open the sink: {0}")]
    Sink(#[from] SinkError),
    #[error(
        "cannot open {device}: this build has no V4L2 support (feature `v4l2`); use --source replay:<dir>"
    )]
    NoV4l2 { device: PathBuf },
}

/// Everything `hfloc run` needs besides the localizer, checked and opened.
pub struct RunPlan {
    /// The config with the overrides applied.
    pub config: BoardConfig,
    pub source: Box<dyn FrameSource>,
    /// Size of the frames `source` delivers.
    pub frame_format: FrameFormat,
    /// Calibration of the frames' camera. Its size may differ from `frame_format` (a replay
    /// resized); resize it to `frame_format` before use.
    pub intrinsics: CameraIntrinsics,
    pub sink: Box<dyn PoseSink>,
    pub loop_config: LoopConfig,
    pub max_frames: Option<u64>,
}

impl std::fmt::Debug for RunPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunPlan")
            .field("board", &self.config.board)
            .field("frame_format", &self.frame_format)
            .field("intrinsics", &self.intrinsics)
            .field("loop_config", &self.loop_config)
            .field("max_frames", &self.max_frames)
            .finish_non_exhaustive()
    }
}

fn require_file(key: &'static str, path: &Path) -> Result<(), ConfigError> {
    if path.is_file() {
        Ok(())
    } else {
        Err(ConfigError::MissingFile {
            key,
            path: path.to_path_buf(),
        })
    }
}

/// A replayed COLMAP scene keeps its calibration beside the images (`scene/cameras.txt` for
/// `scene/images/`); replaying it with the board's intrinsics would give wrong poses.
fn replay_scene_intrinsics(replay: &Path) -> Option<(PathBuf, Result<CameraIntrinsics, String>)> {
    let folder = if replay.is_dir() {
        replay
    } else {
        replay.parent()?
    };
    let cameras = folder.parent()?.join("cameras.txt");
    cameras.is_file().then(|| {
        let intrinsics = CameraIntrinsics::from_cameras_file(&cameras, None);
        (cameras, intrinsics)
    })
}

impl RunPlan {
    /// Applies `overrides`, refuses to start when the model or map is missing, resolves the
    /// intrinsics, opens the source and the sink.
    pub fn prepare(mut config: BoardConfig, overrides: RunOverrides) -> Result<Self, PlanError> {
        if let Some(map) = overrides.map {
            config.map.path = map;
        }
        if let Some(model) = overrides.model {
            config.model.path = model;
        }
        if let Some(global) = overrides.global_model {
            config.model.global_path = Some(global);
        }
        if let Some(sink) = overrides.sink {
            config.sink.target = sink;
        }
        require_file("model.path", &config.model.path)?;
        if let Some(global) = &config.model.global_path {
            require_file("model.global_path", global)?;
        }
        require_file("map.path", &config.map.path)?;

        let configured = match (
            &config.intrinsics.cameras_txt_line,
            &config.intrinsics.cameras_file,
        ) {
            (Some(line), _) => CameraIntrinsics::parse_line(line).map_err(PlanError::Intrinsics)?,
            (None, Some(file)) => {
                require_file("intrinsics.cameras_file", file)?;
                CameraIntrinsics::from_cameras_file(file, config.intrinsics.camera_id)
                    .map_err(PlanError::Intrinsics)?
            }
            (None, None) => {
                return Err(PlanError::Intrinsics("no intrinsics configured".to_owned()));
            }
        };

        let spec = overrides.source.unwrap_or(SourceSpec::Camera);
        let (source, intrinsics): (Box<dyn FrameSource>, CameraIntrinsics) = match spec {
            SourceSpec::Replay(path) => {
                let replay = &config.replay;
                let size = match (replay.width, replay.height) {
                    (Some(width), Some(height)) => ReplaySize::Fixed { width, height },
                    _ => ReplaySize::Native,
                };
                let options = ReplayOptions {
                    rate_hz: Some(replay.rate_hz.unwrap_or(f64::from(config.camera.fps))),
                    looping: replay.looping,
                    size,
                    ..ReplayOptions::default()
                };
                let intrinsics = match replay_scene_intrinsics(&path) {
                    Some((file, Ok(intrinsics))) => {
                        log::info!(
                            "replay: using the scene's intrinsics from {}",
                            file.display()
                        );
                        intrinsics
                    }
                    Some((file, Err(error))) => {
                        log::warn!(
                            "replay: ignoring {} ({error}); using the config's intrinsics",
                            file.display()
                        );
                        configured
                    }
                    None => configured,
                };
                (Box::new(ReplaySource::open(&path, options)?), intrinsics)
            }
            SourceSpec::Camera => (open_v4l2(&config, None)?, configured),
            SourceSpec::V4l2(device) => (open_v4l2(&config, Some(device))?, configured),
        };
        let frame_format = source.format();
        if !same_aspect(&intrinsics, frame_format) {
            log::warn!(
                "intrinsics are for {}x{}, frames are {}x{}: the aspect ratio differs",
                intrinsics.width,
                intrinsics.height,
                frame_format.width,
                frame_format.height
            );
        }
        let sink = open_sink(&config.sink.target)?;
        let loop_config = config.runtime.loop_config();
        Ok(Self {
            config,
            source,
            frame_format,
            intrinsics,
            sink,
            loop_config,
            max_frames: overrides.frames,
        })
    }

    /// Pins the calling thread (and every thread it spawns later) to `runtime.pin_cores`;
    /// does nothing when the list is empty. Call before building the localizer.
    pub fn pin_cores(&self) -> Result<(), PinError> {
        if self.config.runtime.pin_cores.is_empty() {
            return Ok(());
        }
        pin_current_thread(&self.config.runtime.pin_cores)
    }
}

fn same_aspect(intrinsics: &CameraIntrinsics, format: FrameFormat) -> bool {
    let a = f64::from(intrinsics.width) / f64::from(intrinsics.height);
    let b = f64::from(format.width) / f64::from(format.height.max(1));
    (a / b - 1.0).abs() <= 0.01
}

#[cfg(feature = "v4l2")]
fn open_v4l2(
    config: &BoardConfig,
    device: Option<PathBuf>,
) -> Result<Box<dyn FrameSource>, PlanError> {
    let mut options = config.camera.v4l2_options();
    if let Some(device) = device {
        options.device = device;
    }
    Ok(Box::new(hfloc_camera::V4l2Source::open(options)?))
}

#[cfg(not(feature = "v4l2"))]
fn open_v4l2(
    config: &BoardConfig,
    device: Option<PathBuf>,
) -> Result<Box<dyn FrameSource>, PlanError> {
    Err(PlanError::NoV4l2 {
        device: device.unwrap_or_else(|| config.camera.device.clone()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_txt_line_round_trips() {
        let intrinsics =
            CameraIntrinsics::parse_line("1 PINHOLE 1024 683 919.8 921.8 506.5 335.4").unwrap();
        assert_eq!(intrinsics.model, "PINHOLE");
        assert_eq!((intrinsics.width, intrinsics.height), (1024, 683));
        assert_eq!(intrinsics.params, [919.8, 921.8, 506.5, 335.4]);
        assert_eq!(
            intrinsics.to_cameras_txt_line(),
            "1 PINHOLE 1024 683 919.8 921.8 506.5 335.4"
        );
    }

    #[test]
    fn bad_cameras_txt_lines_say_what_is_wrong() {
        let error = |line| CameraIntrinsics::parse_line(line).unwrap_err();
        assert!(error("1 PINHOLE 640").contains("needs CAMERA_ID"));
        assert!(error("1 FISHEYE 640 480 1 2 3").contains("not one of"));
        assert!(error("1 PINHOLE 640 480 1 2 3").contains("takes 4 parameters"));
        assert!(error("1 PINHOLE 640 480 1 2 3 x").contains("`x`"));
        assert!(error("1 PINHOLE 0 480 1 2 3 4").contains("empty"));
    }

    #[test]
    fn cameras_file_with_one_camera_is_read_and_several_need_an_id() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cameras.txt");
        std::fs::write(
            &path,
            "# CAMERA_ID MODEL ...\n1 PINHOLE 640 480 500 500 320 240\n",
        )
        .unwrap();
        assert_eq!(
            CameraIntrinsics::from_cameras_file(&path, None)
                .unwrap()
                .width,
            640
        );
        std::fs::write(
            &path,
            "1 PINHOLE 640 480 500 500 320 240\n2 SIMPLE_PINHOLE 320 240 250 160 120\n",
        )
        .unwrap();
        assert!(
            CameraIntrinsics::from_cameras_file(&path, None)
                .unwrap_err()
                .contains("camera_id")
        );
        assert_eq!(
            CameraIntrinsics::from_cameras_file(&path, Some(2))
                .unwrap()
                .model,
            "SIMPLE_PINHOLE"
        );
    }

    #[test]
    fn source_specs_parse() {
        assert_eq!(
            "replay:../imgs".parse(),
            Ok(SourceSpec::Replay(PathBuf::from("../imgs")))
        );
        assert_eq!(
            "v4l2:/dev/video2".parse(),
            Ok(SourceSpec::V4l2(PathBuf::from("/dev/video2")))
        );
        assert_eq!("camera".parse(), Ok(SourceSpec::Camera));
        assert!("replay:".parse::<SourceSpec>().is_err());
        assert!("rtsp://x".parse::<SourceSpec>().is_err());
    }
}
