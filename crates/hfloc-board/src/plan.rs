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

impl CameraIntrinsics {
    /// Parses one `cameras.txt` line (with `hfloc_map::colmap`'s parser, the only one); the
    /// error says which field is wrong.
    pub fn parse_line(line: &str) -> Result<Self, String> {
        let camera =
            hfloc_map::colmap::parse_camera_line(line, Path::new("intrinsics.cameras_txt_line"), 1)
                .map_err(|e| e.to_string())?;
        Self::localizable(camera).map_err(|e| format!("`{line}`: {e}"))
    }

    /// Reads a COLMAP `cameras.txt`: its only camera, or the one with `camera_id`.
    pub fn from_cameras_file(path: &Path, camera_id: Option<u32>) -> Result<Self, String> {
        let camera =
            hfloc_map::colmap::read_camera(path, camera_id).map_err(|e| match camera_id {
                None if matches!(e, hfloc_map::ColmapError::CameraChoice { .. }) => {
                    format!("{e} (set intrinsics.camera_id)")
                }
                _ => e.to_string(),
            })?;
        Self::localizable(camera).map_err(|e| format!("{}: {e}", path.display()))
    }

    fn localizable(camera: hfloc_map::ColmapCamera) -> Result<Self, String> {
        match camera.model_info() {
            Some(info) if info.is_localizable() => Ok(Self {
                camera_id: camera.id,
                model: camera.model,
                width: camera.width,
                height: camera.height,
                params: camera.params,
            }),
            _ => Err(format!(
                "camera model {} is not one the localizer projects with",
                camera.model
            )),
        }
    }

    /// Whether these intrinsics describe frames of `width x height`: the same size, or the
    /// same aspect ratio (within 1 %), when scaling them is exact
    /// (`hfloc_core::camera::Camera::resized_to`). Another aspect ratio means another crop
    /// or sensor mode, which no scaling fixes: refused, so no run localizes with wrong
    /// intrinsics.
    pub fn check_fits(&self, width: u32, height: u32) -> Result<(), String> {
        if (self.width, self.height) == (width, height) {
            return Ok(());
        }
        let ours = f64::from(self.width) / f64::from(self.height);
        let theirs = f64::from(width) / f64::from(height.max(1));
        if (ours / theirs - 1.0).abs() <= 0.01 {
            log::info!(
                "scaling the {}x{} intrinsics to the {width}x{height} frames",
                self.width,
                self.height
            );
            return Ok(());
        }
        Err(format!(
            "intrinsics are for {}x{} (aspect {ours:.3}) but the frames are {width}x{height} (aspect {theirs:.3}); scaling cannot fix another aspect ratio: calibrate at this size, or replay at a size of the intrinsics' aspect",
            self.width, self.height
        ))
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
        intrinsics
            .check_fits(frame_format.width, frame_format.height)
            .map_err(PlanError::Intrinsics)?;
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
        assert!(error("1 PINHOLE 640").contains("CAMERA_ID MODEL WIDTH HEIGHT"));
        assert!(error("1 FISHEYE 640 480 1 2 3").contains("unknown camera model FISHEYE"));
        assert!(error("1 PINHOLE 640 480 1 2 3").contains("expected 4 for PINHOLE"));
        assert!(error("1 PINHOLE 640 480 1 2 3 x").contains("\"x\""));
        assert!(error("1 PINHOLE 0 480 1 2 3 4").contains("WIDTH"));
        assert!(error("1 FOV 640 480 1 2 3 4 5").contains("not one the localizer"));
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
    fn intrinsics_fit_frames_of_their_aspect_and_refuse_another() {
        let intrinsics = CameraIntrinsics::parse_line("1 PINHOLE 640 480 500 500 320 240").unwrap();
        assert!(intrinsics.check_fits(640, 480).is_ok());
        assert!(intrinsics.check_fits(320, 240).is_ok());
        let error = intrinsics.check_fits(1024, 683).unwrap_err();
        assert!(
            error.contains("640x480") && error.contains("1024x683"),
            "{error}"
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
