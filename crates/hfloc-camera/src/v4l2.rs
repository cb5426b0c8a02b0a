//! V4L2 capture: memory-mapped streaming from a single-planar video-capture node (USB UVC
//! cameras, most CSI bridges), converted to grayscale into the loop's buffers.
//!
//! The device is asked for exactly the configured size and format; a driver that offers
//! something else is refused with what it offered, since the intrinsics are only valid for
//! the configured size. `firmware-config/README.md` lists the `v4l2-ctl` checks to run on the
//! board first.

use std::io;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use v4l::buffer::{Flags, Type};
use v4l::capability::Flags as CapabilityFlags;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::video::capture::Parameters;
use v4l::{Device, Format, FourCC};

use crate::convert::{MjpegDecoder, PixelFormat, grey_to_gray, yuyv_to_gray};
use crate::frame::{FrameFormat, GrayFrame};
use crate::platform::monotonic_now_ns;
use crate::source::{FrameSource, SourceError};

/// What to ask the camera for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct V4l2Options {
    pub device: PathBuf,
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    /// Driver buffers; more absorb scheduling jitter, but a queued frame is an older frame.
    pub buffers: u32,
    /// A dequeue waiting longer counts as [`SourceError::Timeout`].
    pub timeout: Duration,
}

/// An open, streaming device.
struct OpenStream {
    // Declared first so it is dropped (streaming stopped, buffers unmapped) before the device.
    stream: Stream<'static>,
    _device: Device,
    stride: usize,
}

/// Memory-mapped V4L2 capture. Steady state allocates nothing for GREY and YUYV; MJPEG frames
/// pay for the JPEG decoder's scratch (see [`crate::convert`]).
pub struct V4l2Source {
    options: V4l2Options,
    stream: Option<OpenStream>,
    mjpeg: MjpegDecoder,
}

impl std::fmt::Debug for V4l2Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Source")
            .field("options", &self.options)
            .field("open", &self.stream.is_some())
            .finish()
    }
}

const ENOENT: i32 = 2;
const EIO: i32 = 5;
const ENXIO: i32 = 6;
const EBADF: i32 = 9;
const ENODEV: i32 = 19;

impl V4l2Source {
    /// Opens the device and starts nothing yet (streaming begins with the first frame).
    /// An absent device is [`SourceError::Disconnected`]; a device that cannot deliver the
    /// configured mode is [`SourceError::Setup`].
    pub fn open(options: V4l2Options) -> Result<Self, SourceError> {
        let stream = open_stream_catching_panics(&options)?;
        Ok(Self {
            options,
            stream: Some(stream),
            mjpeg: MjpegDecoder::new(),
        })
    }

    fn classify(&self, error: io::Error) -> SourceError {
        classify(&self.options, error)
    }

    fn close(&mut self) {
        if let Some(stream) = self.stream.take() {
            // v4l panics in Drop when stopping the stream fails with anything but ENODEV;
            // a camera going away must never take the process down.
            if catch_unwind(AssertUnwindSafe(move || drop(stream))).is_err() {
                log::warn!(
                    "v4l2 {}: closing the stream failed",
                    self.options.device.display()
                );
            }
        }
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        self.close();
    }
}

fn classify(options: &V4l2Options, error: io::Error) -> SourceError {
    let device = options.device.clone();
    if error.kind() == io::ErrorKind::TimedOut {
        return SourceError::Timeout {
            device,
            timeout: options.timeout,
        };
    }
    match error.raw_os_error() {
        Some(ENOENT | EIO | ENXIO | EBADF | ENODEV) => SourceError::Disconnected {
            device,
            source: error,
        },
        _ => SourceError::Io {
            device,
            source: error,
        },
    }
}

fn setup_error(options: &V4l2Options, reason: String) -> SourceError {
    SourceError::Setup {
        device: options.device.clone(),
        reason,
    }
}

fn open_stream_catching_panics(options: &V4l2Options) -> Result<OpenStream, SourceError> {
    // v4l's format conversions `expect` valid enum values from the driver.
    catch_unwind(AssertUnwindSafe(|| open_stream(options))).unwrap_or_else(|_| {
        Err(setup_error(
            options,
            "the v4l crate panicked on the driver's answer".to_owned(),
        ))
    })
}

fn open_stream(options: &V4l2Options) -> Result<OpenStream, SourceError> {
    let device = Device::with_path(&options.device).map_err(|e| classify(options, e))?;
    let caps = device.query_caps().map_err(|e| classify(options, e))?;
    if !caps.capabilities.contains(CapabilityFlags::VIDEO_CAPTURE) {
        let hint = if caps
            .capabilities
            .contains(CapabilityFlags::VIDEO_CAPTURE_MPLANE)
        {
            " (it is multi-planar, which this source does not support)"
        } else {
            ""
        };
        return Err(setup_error(
            options,
            format!(
                "{} ({}) is not a video capture device{hint}",
                caps.card, caps.driver
            ),
        ));
    }
    if !caps.capabilities.contains(CapabilityFlags::STREAMING) {
        return Err(setup_error(
            options,
            format!(
                "{} ({}) does not support streaming I/O",
                caps.card, caps.driver
            ),
        ));
    }

    let fourcc = FourCC::new(&options.format.fourcc());
    let wanted = Format::new(options.width, options.height, fourcc);
    let got = device
        .set_format(&wanted)
        .map_err(|e| classify(options, e))?;
    if got.width != options.width || got.height != options.height || got.fourcc != fourcc {
        return Err(setup_error(
            options,
            format!(
                "asked for {} {}x{}, the driver offers {} {}x{}; pick a mode from `v4l2-ctl -d {} --list-formats-ext`",
                options.format.name(),
                options.width,
                options.height,
                got.fourcc,
                got.width,
                got.height,
                options.device.display()
            ),
        ));
    }
    // Not every driver lets the rate be set; the achieved rate is in the loop's statistics.
    match device.set_params(&Parameters::with_fps(options.fps)) {
        Ok(params) if params.interval.numerator > 0 => {
            let fps = f64::from(params.interval.denominator) / f64::from(params.interval.numerator);
            if (fps - f64::from(options.fps)).abs() > 0.5 {
                log::warn!(
                    "v4l2 {}: asked for {} fps, the driver set {fps:.1}",
                    options.device.display(),
                    options.fps
                );
            }
        }
        Ok(_) => {}
        Err(error) => log::warn!(
            "v4l2 {}: cannot set {} fps: {error}",
            options.device.display(),
            options.fps
        ),
    }

    let mut stream = Stream::with_buffers(&device, Type::VideoCapture, options.buffers)
        .map_err(|e| classify(options, e))?;
    // v4l takes the timeout as i32 milliseconds.
    stream.set_timeout(options.timeout.min(Duration::from_millis(i32::MAX as u64)));
    log::info!(
        "v4l2 {}: {} ({}) streaming {} {}x{} at {} fps, {} buffers",
        options.device.display(),
        caps.card,
        caps.driver,
        options.format.name(),
        options.width,
        options.height,
        options.fps,
        options.buffers
    );
    Ok(OpenStream {
        stream,
        _device: device,
        stride: got.stride as usize,
    })
}

/// Converts the driver's capture time to the loop's clocks. With monotonic driver
/// timestamps the frame's age at dequeue is known, so a frame that waited in the driver's
/// queue is dated (and its deadline set) by when it was captured, not when it was read.
fn capture_time(timestamp: v4l::Timestamp, flags: Flags) -> (u64, Instant) {
    let now = Instant::now();
    let now_ns = monotonic_now_ns();
    if flags & Flags::TIMESTAMP_MASK != Flags::TIMESTAMP_MONOTONIC {
        return (now_ns, now);
    }
    let driver_ns = u64::try_from(timestamp.sec).unwrap_or(0) * 1_000_000_000
        + u64::try_from(timestamp.usec).unwrap_or(0) * 1_000;
    let age = Duration::from_nanos(now_ns.saturating_sub(driver_ns));
    (driver_ns, now.checked_sub(age).unwrap_or(now))
}

impl FrameSource for V4l2Source {
    fn format(&self) -> FrameFormat {
        FrameFormat {
            width: self.options.width,
            height: self.options.height,
        }
    }

    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError> {
        let (width, height, format) =
            (self.options.width, self.options.height, self.options.format);
        let Some(open) = self.stream.as_mut() else {
            return Err(SourceError::Disconnected {
                device: self.options.device.clone(),
                source: io::Error::new(io::ErrorKind::NotConnected, "stream is closed"),
            });
        };
        let stride = open.stride;
        let (bytes, meta) = match CaptureStream::next(&mut open.stream) {
            Ok((bytes, meta)) => (bytes, *meta),
            Err(error) => return Err(self.classify(error)),
        };
        if meta.flags.contains(Flags::ERROR) {
            return Err(SourceError::CorruptFrame {
                reason: "driver flagged the buffer as corrupt".to_owned(),
            });
        }
        // Some drivers leave bytesused at 0 for fixed-size formats.
        let used = match meta.bytesused as usize {
            0 => bytes.len(),
            used => used.min(bytes.len()),
        };
        let data = &bytes[..used];
        let converted = match format {
            PixelFormat::Grey => grey_to_gray(data, stride, width, height, into.pixels_mut()),
            PixelFormat::Yuyv => yuyv_to_gray(data, stride, width, height, into.pixels_mut()),
            PixelFormat::Mjpeg => self
                .mjpeg
                .decode_into(data, width, height, into.pixels_mut()),
        };
        converted.map_err(|error| SourceError::CorruptFrame {
            reason: error.to_string(),
        })?;
        let (timestamp_ns, captured_at) = capture_time(meta.timestamp, meta.flags);
        into.set_capture_time(timestamp_ns, captured_at);
        Ok(())
    }

    /// Closes the device and opens it again (a replugged USB camera reappears at its node).
    fn restart(&mut self) -> Result<(), SourceError> {
        self.close();
        self.stream = Some(open_stream_catching_panics(&self.options)?);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(device: &str) -> V4l2Options {
        V4l2Options {
            device: PathBuf::from(device),
            format: PixelFormat::Yuyv,
            width: 640,
            height: 480,
            fps: 30,
            buffers: 4,
            timeout: Duration::from_secs(1),
        }
    }

    #[test]
    fn absent_device_is_a_disconnection_not_a_panic() {
        let error = V4l2Source::open(options("/dev/hfloc-no-such-camera")).unwrap_err();
        assert!(matches!(error, SourceError::Disconnected { .. }), "{error}");
        assert!(error.needs_restart());
        assert!(
            error.to_string().contains("/dev/hfloc-no-such-camera"),
            "{error}"
        );
    }

    #[test]
    fn a_file_that_is_not_a_camera_is_refused() {
        let file = tempfile::NamedTempFile::new().unwrap();
        let error = V4l2Source::open(options(file.path().to_str().unwrap())).unwrap_err();
        // VIDIOC_QUERYCAP on a regular file fails with ENOTTY.
        assert!(
            matches!(error, SourceError::Io { .. } | SourceError::Setup { .. }),
            "{error}"
        );
    }

    #[test]
    fn timeouts_and_unplugs_are_classified() {
        let o = options("/dev/video0");
        assert!(matches!(
            classify(&o, io::Error::new(io::ErrorKind::TimedOut, "x")),
            SourceError::Timeout { .. }
        ));
        assert!(matches!(
            classify(&o, io::Error::from_raw_os_error(ENODEV)),
            SourceError::Disconnected { .. }
        ));
        assert!(matches!(
            classify(&o, io::Error::from_raw_os_error(22)),
            SourceError::Io { .. }
        ));
    }

    #[test]
    fn monotonic_driver_timestamps_date_the_frame_in_the_past() {
        let now_ns = monotonic_now_ns();
        let age_ns = 30_000_000; // 30 ms in the driver's queue
        let captured_ns = now_ns - age_ns;
        let stamp = v4l::Timestamp::new(
            (captured_ns / 1_000_000_000) as _,
            ((captured_ns % 1_000_000_000) / 1000) as _,
        );
        let (timestamp_ns, captured_at) = capture_time(stamp, Flags::TIMESTAMP_MONOTONIC);
        assert_eq!(timestamp_ns, captured_ns / 1000 * 1000);
        assert!(captured_at.elapsed() >= Duration::from_millis(29));
        let (_, unknown_clock) = capture_time(stamp, Flags::TIMESTAMP_COPY);
        assert!(unknown_clock.elapsed() < Duration::from_millis(29));
    }
}
