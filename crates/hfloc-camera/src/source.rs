//! Frame sources behind one trait, and the replay source.
//!
//! Replay is not a mock: it runs through the same loop, deadlines and sinks as a camera. Its
//! images are decoded once, at construction, so serving a frame is a `memcpy` and allocates
//! nothing.

use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::frame::{FrameFormat, GrayFrame};
use crate::platform::monotonic_now_ns;

/// Why a source gave no frame. The loop restarts the source with backoff on everything but
/// [`SourceError::EndOfStream`] (the loop ends) and [`SourceError::CorruptFrame`] (the next
/// frame is requested at once).
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("camera {device} disconnected: {source}")]
    Disconnected { device: PathBuf, source: io::Error },
    #[error("camera {device} delivered no frame within {timeout:?}")]
    Timeout { device: PathBuf, timeout: Duration },
    #[error("camera {device} failed: {source}")]
    Io { device: PathBuf, source: io::Error },
    #[error("camera {device} cannot be set up: {reason}")]
    Setup { device: PathBuf, reason: String },
    #[error("dropped a corrupt frame: {reason}")]
    CorruptFrame { reason: String },
    #[error("frame source panicked: {reason}")]
    Panicked { reason: String },
    #[error("replay: {path}: {reason}")]
    Replay { path: PathBuf, reason: String },
    #[error("end of stream")]
    EndOfStream,
}

impl SourceError {
    /// True when the loop should restart the source (with backoff) before asking again.
    pub fn needs_restart(&self) -> bool {
        !matches!(self, Self::EndOfStream | Self::CorruptFrame { .. })
    }
}

/// A camera or anything that acts like one. Runs on the capture thread.
pub trait FrameSource: Send {
    /// Size of the frames `next_frame` writes; fixed for the source's lifetime.
    fn format(&self) -> FrameFormat;

    /// Blocks until the next frame is available and writes it into `into` (whose format is
    /// `self.format()`), with its capture time. Must not allocate in steady state.
    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError>;

    /// Re-establishes the stream after an error (reopen the device, resynchronise the clock).
    fn restart(&mut self) -> Result<(), SourceError>;
}

impl<S: FrameSource + ?Sized> FrameSource for Box<S> {
    fn format(&self) -> FrameFormat {
        (**self).format()
    }

    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError> {
        (**self).next_frame(into)
    }

    fn restart(&mut self) -> Result<(), SourceError> {
        (**self).restart()
    }
}

/// Output size of replayed frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplaySize {
    /// The first image's size; later images of another size are resized to it.
    Native,
    /// Every image resized to this size (a camera of that resolution).
    Fixed { width: u32, height: u32 },
}

/// How a folder is replayed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayOptions {
    /// Frames per second; `None` serves frames as fast as the loop takes them.
    pub rate_hz: Option<f64>,
    /// Start again at the first image after the last one; otherwise the stream ends.
    pub looping: bool,
    pub size: ReplaySize,
    /// Refuse folders whose decoded frames would exceed this many bytes.
    pub max_bytes: usize,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            rate_hz: Some(30.0),
            looping: true,
            size: ReplaySize::Native,
            max_bytes: 1 << 30,
        }
    }
}

/// One replayed image: its decoded pixels, or the file that could not be decoded.
#[derive(Debug)]
enum Slot {
    Frame(Vec<u8>),
    /// Served as [`SourceError::CorruptFrame`] in its turn, as a camera delivers a corrupt
    /// frame: the loop counts it and asks for the next one.
    Corrupt(PathBuf),
}

/// Serves decoded images at a fixed rate, like a camera.
#[derive(Debug)]
pub struct ReplaySource {
    origin: PathBuf,
    format: FrameFormat,
    frames: Vec<Slot>,
    period: Option<Duration>,
    looping: bool,
    next_index: usize,
    next_due: Option<Instant>,
}

const IMAGE_EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

fn replay_error(path: &Path, reason: impl Into<String>) -> SourceError {
    SourceError::Replay {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// The images of a folder (sorted by name), or the files a list file names (one per line,
/// relative to the list's folder, `#` starts a comment).
pub fn replay_image_paths(path: &Path) -> Result<Vec<PathBuf>, SourceError> {
    let metadata =
        std::fs::metadata(path).map_err(|e| replay_error(path, format!("cannot read: {e}")))?;
    let paths = if metadata.is_dir() {
        let mut paths = Vec::new();
        let entries =
            std::fs::read_dir(path).map_err(|e| replay_error(path, format!("cannot list: {e}")))?;
        for entry in entries {
            let entry = entry.map_err(|e| replay_error(path, format!("cannot list: {e}")))?;
            let file = entry.path();
            let is_image = file
                .extension()
                .and_then(|ext| ext.to_str())
                .is_some_and(|ext| {
                    IMAGE_EXTENSIONS
                        .iter()
                        .any(|known| ext.eq_ignore_ascii_case(known))
                });
            if is_image && file.is_file() {
                paths.push(file);
            }
        }
        paths.sort();
        paths
    } else {
        let text = std::fs::read_to_string(path)
            .map_err(|e| replay_error(path, format!("cannot read list: {e}")))?;
        let base = path.parent().unwrap_or(Path::new("."));
        text.lines()
            .map(str::trim)
            .filter(|line| !line.is_empty() && !line.starts_with('#'))
            .map(|line| base.join(line))
            .collect()
    };
    if paths.is_empty() {
        return Err(replay_error(
            path,
            format!("no images (looked for {})", IMAGE_EXTENSIONS.join(", ")),
        ));
    }
    Ok(paths)
}

impl ReplaySource {
    /// Decodes every image of a folder or list file into memory, converted to grayscale and
    /// sized per `options.size`. A file that cannot be read or decoded is logged once, here,
    /// and served as a corrupt frame in its turn; only a folder with no decodable image is
    /// refused.
    pub fn open(path: &Path, options: ReplayOptions) -> Result<Self, SourceError> {
        let paths = replay_image_paths(path)?;
        let mut format = match options.size {
            ReplaySize::Fixed { width, height } => Some(FrameFormat { width, height }),
            ReplaySize::Native => None,
        };
        let mut frames = Vec::with_capacity(paths.len());
        let mut total_bytes = 0usize;
        for image_path in &paths {
            let image = match image::open(image_path) {
                Ok(image) => image.into_luma8(),
                Err(e) => {
                    log::warn!(
                        "replay: {} cannot be decoded ({e}); it is skipped as a corrupt frame",
                        image_path.display()
                    );
                    frames.push(Slot::Corrupt(image_path.clone()));
                    continue;
                }
            };
            let wanted = *format.get_or_insert(FrameFormat {
                width: image.width(),
                height: image.height(),
            });
            let image = if (image.width(), image.height()) == (wanted.width, wanted.height) {
                image
            } else {
                warn_on_aspect_change(image_path, image.width(), image.height(), wanted);
                image::imageops::resize(
                    &image,
                    wanted.width,
                    wanted.height,
                    image::imageops::FilterType::Triangle,
                )
            };
            total_bytes += wanted.pixel_count();
            if total_bytes > options.max_bytes {
                return Err(replay_error(
                    path,
                    format!(
                        "{} images of {}x{} exceed the replay memory limit of {} bytes; use a list file or a smaller size",
                        paths.len(),
                        wanted.width,
                        wanted.height,
                        options.max_bytes
                    ),
                ));
            }
            frames.push(Slot::Frame(image.into_raw()));
        }
        let corrupt = frames
            .iter()
            .filter(|f| matches!(f, Slot::Corrupt(_)))
            .count();
        let Some(format) = format.filter(|_| corrupt < frames.len()) else {
            return Err(replay_error(
                path,
                format!("none of its {} images can be decoded", frames.len()),
            ));
        };
        log::info!(
            "replay: {} images from {} at {}x{} ({corrupt} corrupt)",
            frames.len(),
            path.display(),
            format.width,
            format.height
        );
        Self::from_slots(path, format, frames, options)
    }

    /// A source over frames already in memory (each `width * height` bytes); `origin` names
    /// them in errors.
    pub fn from_frames(
        origin: &Path,
        format: FrameFormat,
        frames: Vec<Vec<u8>>,
        options: ReplayOptions,
    ) -> Result<Self, SourceError> {
        let slots = frames.into_iter().map(Slot::Frame).collect();
        Self::from_slots(origin, format, slots, options)
    }

    fn from_slots(
        origin: &Path,
        format: FrameFormat,
        frames: Vec<Slot>,
        options: ReplayOptions,
    ) -> Result<Self, SourceError> {
        if format.width == 0 || format.height == 0 {
            return Err(replay_error(
                origin,
                format!("frame size {}x{} is empty", format.width, format.height),
            ));
        }
        if frames.is_empty() {
            return Err(replay_error(origin, "no frames"));
        }
        let wrong_size = frames
            .iter()
            .enumerate()
            .find_map(|(index, slot)| match slot {
                Slot::Frame(frame) if frame.len() != format.pixel_count() => {
                    Some((index, frame.len()))
                }
                _ => None,
            });
        if let Some((bad, len)) = wrong_size {
            return Err(replay_error(
                origin,
                format!(
                    "frame {bad} has {len} bytes, {}x{} needs {}",
                    format.width,
                    format.height,
                    format.pixel_count()
                ),
            ));
        }
        let period = match options.rate_hz {
            None => None,
            Some(rate) if rate.is_finite() && rate > 0.0 => {
                Some(Duration::from_secs_f64(1.0 / rate))
            }
            Some(rate) => {
                return Err(replay_error(
                    origin,
                    format!("rate {rate} Hz is not a positive number"),
                ));
            }
        };
        Ok(Self {
            origin: origin.to_path_buf(),
            format,
            frames,
            period,
            looping: options.looping,
            next_index: 0,
            next_due: None,
        })
    }

    /// Number of distinct images, corrupt ones included.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Number of images that could not be decoded (each served as a corrupt frame).
    pub fn corrupt_count(&self) -> usize {
        self.frames
            .iter()
            .filter(|f| matches!(f, Slot::Corrupt(_)))
            .count()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn origin(&self) -> &Path {
        &self.origin
    }

    /// Sleeps until the next frame is due, like a camera exposing at its rate. A consumer that
    /// falls behind does not get a burst of frames afterwards: the schedule restarts from now.
    fn wait_for_schedule(&mut self) {
        let Some(period) = self.period else { return };
        let now = Instant::now();
        let due = match self.next_due {
            Some(due) if due + period >= now => due,
            _ => now,
        };
        if due > now {
            std::thread::sleep(due - now);
        }
        self.next_due = Some(due + period);
    }
}

fn warn_on_aspect_change(path: &Path, width: u32, height: u32, wanted: FrameFormat) {
    let from = f64::from(width) / f64::from(height.max(1));
    let to = f64::from(wanted.width) / f64::from(wanted.height.max(1));
    if (from / to - 1.0).abs() > 0.01 {
        log::warn!(
            "replay: {} is {width}x{height}, resized to {}x{} changes its aspect ratio; intrinsics must match the resized frames",
            path.display(),
            wanted.width,
            wanted.height
        );
    }
}

impl FrameSource for ReplaySource {
    fn format(&self) -> FrameFormat {
        self.format
    }

    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError> {
        if self.next_index >= self.frames.len() {
            if !self.looping {
                return Err(SourceError::EndOfStream);
            }
            self.next_index = 0;
        }
        if into.format() != self.format {
            return Err(replay_error(
                &self.origin,
                format!(
                    "frame buffer is {}x{}, replay serves {}x{}",
                    into.width(),
                    into.height(),
                    self.format.width,
                    self.format.height
                ),
            ));
        }
        self.wait_for_schedule();
        let slot = &self.frames[self.next_index];
        self.next_index += 1;
        match slot {
            Slot::Frame(pixels) => {
                into.pixels_mut().copy_from_slice(pixels);
                into.set_capture_time(monotonic_now_ns(), Instant::now());
                Ok(())
            }
            Slot::Corrupt(path) => Err(SourceError::CorruptFrame {
                reason: format!("replay: {} cannot be decoded", path.display()),
            }),
        }
    }

    fn restart(&mut self) -> Result<(), SourceError> {
        self.next_due = None;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_source(frame_count: u8, looping: bool) -> ReplaySource {
        let format = FrameFormat {
            width: 2,
            height: 2,
        };
        let frames = (0..frame_count).map(|i| vec![i; 4]).collect();
        let options = ReplayOptions {
            rate_hz: None,
            looping,
            ..ReplayOptions::default()
        };
        ReplaySource::from_frames(Path::new("memory"), format, frames, options).unwrap()
    }

    #[test]
    fn replay_serves_frames_in_order_then_ends_without_looping() {
        let mut source = tiny_source(3, false);
        let mut frame = GrayFrame::new(source.format());
        for expected in 0..3 {
            source.next_frame(&mut frame).unwrap();
            assert_eq!(frame.pixels()[0], expected);
        }
        assert!(matches!(
            source.next_frame(&mut frame),
            Err(SourceError::EndOfStream)
        ));
    }

    #[test]
    fn replay_loops_back_to_the_first_frame() {
        let mut source = tiny_source(2, true);
        let mut frame = GrayFrame::new(source.format());
        let seen: Vec<u8> = (0..5)
            .map(|_| {
                source.next_frame(&mut frame).unwrap();
                frame.pixels()[0]
            })
            .collect();
        assert_eq!(seen, [0, 1, 0, 1, 0]);
    }

    #[test]
    fn replay_timestamps_increase() {
        let mut source = tiny_source(2, true);
        let mut frame = GrayFrame::new(source.format());
        source.next_frame(&mut frame).unwrap();
        let first = frame.timestamp_ns();
        source.next_frame(&mut frame).unwrap();
        assert!(frame.timestamp_ns() >= first);
    }

    #[test]
    fn frames_of_the_wrong_size_are_refused() {
        let format = FrameFormat {
            width: 2,
            height: 2,
        };
        let error = ReplaySource::from_frames(
            Path::new("memory"),
            format,
            vec![vec![0; 3]],
            ReplayOptions::default(),
        )
        .unwrap_err();
        assert!(error.to_string().contains("frame 0 has 3 bytes"), "{error}");
    }

    #[test]
    fn non_positive_rate_is_refused() {
        let format = FrameFormat {
            width: 1,
            height: 1,
        };
        let options = ReplayOptions {
            rate_hz: Some(0.0),
            ..ReplayOptions::default()
        };
        let error = ReplaySource::from_frames(Path::new("memory"), format, vec![vec![0]], options)
            .unwrap_err();
        assert!(error.to_string().contains("rate 0 Hz"), "{error}");
    }

    fn write_gray_png(path: &Path, width: u32, height: u32, value: u8) {
        image::GrayImage::from_pixel(width, height, image::Luma([value]))
            .save(path)
            .unwrap();
    }

    #[test]
    fn folder_is_replayed_in_name_order_and_other_files_are_ignored() {
        let dir = tempfile::tempdir().unwrap();
        write_gray_png(&dir.path().join("b.png"), 4, 3, 20);
        write_gray_png(&dir.path().join("a.png"), 4, 3, 10);
        std::fs::write(dir.path().join("notes.txt"), "not an image").unwrap();
        let options = ReplayOptions {
            rate_hz: None,
            looping: false,
            ..ReplayOptions::default()
        };
        let mut source = ReplaySource::open(dir.path(), options).unwrap();
        assert_eq!(source.len(), 2);
        assert_eq!(
            source.format(),
            FrameFormat {
                width: 4,
                height: 3
            }
        );
        let mut frame = GrayFrame::new(source.format());
        source.next_frame(&mut frame).unwrap();
        assert_eq!(frame.pixels()[0], 10);
        source.next_frame(&mut frame).unwrap();
        assert_eq!(frame.pixels()[0], 20);
    }

    #[test]
    fn list_file_names_images_relative_to_itself_and_sizes_are_fixed() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("images")).unwrap();
        write_gray_png(&dir.path().join("images/x.png"), 8, 6, 50);
        write_gray_png(&dir.path().join("images/y.png"), 8, 6, 60);
        let list = dir.path().join("sequence.txt");
        std::fs::write(&list, "# replay order\nimages/y.png\n\nimages/x.png\n").unwrap();
        let options = ReplayOptions {
            rate_hz: None,
            looping: false,
            size: ReplaySize::Fixed {
                width: 4,
                height: 3,
            },
            ..ReplayOptions::default()
        };
        let mut source = ReplaySource::open(&list, options).unwrap();
        assert_eq!(
            source.format(),
            FrameFormat {
                width: 4,
                height: 3
            }
        );
        let mut frame = GrayFrame::new(source.format());
        source.next_frame(&mut frame).unwrap();
        assert_eq!(frame.pixels()[0], 60);
    }

    #[test]
    fn empty_folder_and_missing_path_are_refused_with_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let error = ReplaySource::open(dir.path(), ReplayOptions::default()).unwrap_err();
        assert!(error.to_string().contains("no images"), "{error}");
        let missing = dir.path().join("missing");
        let error = ReplaySource::open(&missing, ReplayOptions::default()).unwrap_err();
        assert!(error.to_string().contains("missing"), "{error}");
    }

    #[test]
    fn undecodable_image_is_served_as_a_corrupt_frame_in_its_turn() {
        let dir = tempfile::tempdir().unwrap();
        write_gray_png(&dir.path().join("a.png"), 4, 2, 10);
        std::fs::write(dir.path().join("b.jpg"), b"not a jpeg").unwrap();
        write_gray_png(&dir.path().join("c.png"), 4, 2, 30);
        let options = ReplayOptions {
            rate_hz: None,
            looping: false,
            ..ReplayOptions::default()
        };
        let mut source = ReplaySource::open(dir.path(), options).unwrap();
        assert_eq!((source.len(), source.corrupt_count()), (3, 1));
        let mut frame = GrayFrame::new(source.format());
        source.next_frame(&mut frame).unwrap();
        assert_eq!(frame.pixels()[0], 10);
        let error = source.next_frame(&mut frame).unwrap_err();
        assert!(matches!(error, SourceError::CorruptFrame { .. }), "{error}");
        assert!(!error.needs_restart());
        assert!(error.to_string().contains("b.jpg"), "{error}");
        source.next_frame(&mut frame).unwrap();
        assert_eq!(frame.pixels()[0], 30);
        assert!(matches!(
            source.next_frame(&mut frame),
            Err(SourceError::EndOfStream)
        ));
    }

    #[test]
    fn folder_without_a_decodable_image_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("broken.jpg"), b"not a jpeg").unwrap();
        let error = ReplaySource::open(dir.path(), ReplayOptions::default()).unwrap_err();
        assert!(error.to_string().contains("can be decoded"), "{error}");
    }

    #[test]
    fn replay_memory_limit_is_enforced() {
        let dir = tempfile::tempdir().unwrap();
        write_gray_png(&dir.path().join("a.png"), 16, 16, 1);
        let options = ReplayOptions {
            max_bytes: 100,
            ..ReplayOptions::default()
        };
        let error = ReplaySource::open(dir.path(), options).unwrap_err();
        assert!(error.to_string().contains("memory limit"), "{error}");
    }
}
