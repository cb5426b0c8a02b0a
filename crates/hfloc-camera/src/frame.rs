//! The grayscale frame buffer every source fills and every processor reads.

use std::time::Instant;

/// Size of the grayscale frames a source delivers. Fixed for the source's lifetime, so the
/// loop can allocate its buffers once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameFormat {
    pub width: u32,
    pub height: u32,
}

impl FrameFormat {
    /// Bytes of one tightly packed 8-bit frame.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// One 8-bit grayscale frame in a buffer allocated once, at construction, and reused for the
/// whole run: sources write into it, the loop recycles it between threads.
///
/// Rows are tightly packed (`stride() == width()`); sources convert from the driver's
/// `bytesperline` while copying, so processors never see padding.
#[derive(Debug, Clone)]
pub struct GrayFrame {
    pixels: Vec<u8>,
    format: FrameFormat,
    sequence: u64,
    timestamp_ns: u64,
    captured_at: Instant,
}

impl GrayFrame {
    /// Allocates the pixel buffer for `format`, zero-filled. The only allocation a frame makes.
    pub fn new(format: FrameFormat) -> Self {
        Self {
            pixels: vec![0; format.pixel_count()],
            format,
            sequence: 0,
            timestamp_ns: 0,
            captured_at: Instant::now(),
        }
    }

    pub fn format(&self) -> FrameFormat {
        self.format
    }

    pub fn width(&self) -> u32 {
        self.format.width
    }

    pub fn height(&self) -> u32 {
        self.format.height
    }

    /// Bytes between the starts of two rows; always the width (rows are packed).
    pub fn stride(&self) -> usize {
        self.format.width as usize
    }

    /// Row-major pixels, `width * height` bytes.
    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }

    /// Mutable pixels for sources; the length never changes.
    pub fn pixels_mut(&mut self) -> &mut [u8] {
        &mut self.pixels
    }

    /// One row of pixels; `None` past the last row.
    pub fn row(&self, y: u32) -> Option<&[u8]> {
        if y >= self.format.height {
            return None;
        }
        let start = y as usize * self.stride();
        self.pixels.get(start..start + self.stride())
    }

    /// Loop-wide frame number, assigned by the capture thread in capture order and monotonic
    /// across source restarts (driver sequence numbers reset when a camera reconnects).
    pub fn sequence(&self) -> u64 {
        self.sequence
    }

    /// Capture time in nanoseconds of `CLOCK_MONOTONIC`: the driver's timestamp for V4L2,
    /// the serve time for replay. This is the timestamp written to the sinks.
    pub fn timestamp_ns(&self) -> u64 {
        self.timestamp_ns
    }

    /// Capture time on [`Instant`]'s clock; frame deadlines and latencies count from here, so
    /// a frame that waited in the driver's queue is already late when it is dequeued.
    pub fn captured_at(&self) -> Instant {
        self.captured_at
    }

    /// Records when the pixels now in the buffer were captured. Called by sources.
    pub fn set_capture_time(&mut self, timestamp_ns: u64, captured_at: Instant) {
        self.timestamp_ns = timestamp_ns;
        self.captured_at = captured_at;
    }

    pub(crate) fn set_sequence(&mut self, sequence: u64) {
        self.sequence = sequence;
    }

    /// A 64-bit FNV-1a checksum of the pixels: cheap, allocation-free, and enough to tell
    /// frames apart in tests and logs.
    pub fn checksum(&self) -> u64 {
        self.pixels
            .iter()
            .fold(0xcbf2_9ce4_8422_2325_u64, |hash, &byte| {
                (hash ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3)
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_frame_has_packed_rows_of_the_format() {
        let frame = GrayFrame::new(FrameFormat {
            width: 4,
            height: 3,
        });
        assert_eq!(frame.pixels().len(), 12);
        assert_eq!(frame.stride(), 4);
        assert_eq!(frame.row(2).map(<[u8]>::len), Some(4));
        assert!(frame.row(3).is_none());
    }

    #[test]
    fn checksum_changes_with_content() {
        let mut frame = GrayFrame::new(FrameFormat {
            width: 2,
            height: 2,
        });
        let before = frame.checksum();
        frame.pixels_mut()[3] = 9;
        assert_ne!(before, frame.checksum());
    }
}
