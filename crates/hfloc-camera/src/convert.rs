//! Driver pixel formats to packed 8-bit grayscale, written into the caller's buffer.
//!
//! GREY and YUYV convert without allocating (a strided copy, and taking every other byte).
//! MJPEG goes through `zune-jpeg`, which decodes straight to luma into the caller's buffer
//! but builds its own per-frame scratch (component planes, MCU rows) on the heap: MJPEG is
//! the one format that allocates per frame (measured by `tests/zero_alloc_loop.rs`). Ask the
//! camera for GREY or YUYV where the board allows it.

use zune_jpeg::JpegDecoder;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

/// Camera pixel formats the V4L2 source converts to grayscale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8-bit luma, copied.
    Grey,
    /// Packed 4:2:2, luma taken.
    Yuyv,
    /// Motion JPEG, decoded to luma (allocates per frame inside the decoder).
    Mjpeg,
}

impl PixelFormat {
    /// The V4L2 fourcc.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            Self::Grey => *b"GREY",
            Self::Yuyv => *b"YUYV",
            Self::Mjpeg => *b"MJPG",
        }
    }

    /// The name configs and messages use (`GREY`, `YUYV`, `MJPEG`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Grey => "GREY",
            Self::Yuyv => "YUYV",
            Self::Mjpeg => "MJPEG",
        }
    }
}

impl std::str::FromStr for PixelFormat {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        [Self::Grey, Self::Yuyv, Self::Mjpeg]
            .into_iter()
            .find(|format| format.name() == text)
            .ok_or_else(|| {
                format!("unknown pixel format `{text}`, expected one of GREY, YUYV, MJPEG")
            })
    }
}

/// Why a driver buffer could not be turned into a frame. Constructing one does not allocate
/// except for [`ConvertError::Jpeg`], which carries the decoder's message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error(
        "driver buffer holds {got} bytes, {format} {width}x{height} with stride {stride} needs {needed}"
    )]
    ShortBuffer {
        format: &'static str,
        width: u32,
        height: u32,
        stride: usize,
        needed: usize,
        got: usize,
    },
    #[error("{format} stride {stride} is smaller than one row ({row_bytes} bytes)")]
    StrideTooSmall {
        format: &'static str,
        stride: usize,
        row_bytes: usize,
    },
    #[error("destination holds {got} bytes, a {width}x{height} gray frame needs {needed}")]
    DestinationSize {
        width: u32,
        height: u32,
        needed: usize,
        got: usize,
    },
    #[error(
        "MJPEG frame is {got_width}x{got_height}, the stream was configured for {width}x{height}"
    )]
    JpegSize {
        width: u32,
        height: u32,
        got_width: usize,
        got_height: usize,
    },
    #[error("MJPEG frame does not decode: {0}")]
    Jpeg(String),
}

fn check_destination(dst: &[u8], width: u32, height: u32) -> Result<(), ConvertError> {
    let needed = width as usize * height as usize;
    if dst.len() != needed {
        return Err(ConvertError::DestinationSize {
            width,
            height,
            needed,
            got: dst.len(),
        });
    }
    Ok(())
}

/// Checks that a strided source of `bytes_per_pixel`-wide pixels covers the frame, and
/// returns the stride to use (`0` means packed, as some drivers report).
fn checked_stride(
    format: &'static str,
    src: &[u8],
    stride: usize,
    width: u32,
    height: u32,
    bytes_per_pixel: usize,
) -> Result<usize, ConvertError> {
    let row_bytes = width as usize * bytes_per_pixel;
    let stride = if stride == 0 { row_bytes } else { stride };
    if stride < row_bytes {
        return Err(ConvertError::StrideTooSmall {
            format,
            stride,
            row_bytes,
        });
    }
    // The last row need not carry its padding.
    let needed = if height == 0 {
        0
    } else {
        stride * (height as usize - 1) + row_bytes
    };
    if src.len() < needed {
        return Err(ConvertError::ShortBuffer {
            format,
            width,
            height,
            stride,
            needed,
            got: src.len(),
        });
    }
    Ok(stride)
}

/// Copies an 8-bit GREY buffer with `stride` bytes per row into the packed `dst`.
pub fn grey_to_gray(
    src: &[u8],
    stride: usize,
    width: u32,
    height: u32,
    dst: &mut [u8],
) -> Result<(), ConvertError> {
    check_destination(dst, width, height)?;
    let stride = checked_stride("GREY", src, stride, width, height, 1)?;
    let row_bytes = width as usize;
    if row_bytes == 0 {
        return Ok(());
    }
    for (dst_row, src_row) in dst.chunks_exact_mut(row_bytes).zip(src.chunks(stride)) {
        dst_row.copy_from_slice(&src_row[..row_bytes]);
    }
    Ok(())
}

/// Keeps the luma bytes of a packed YUYV (Y0 U Y1 V) buffer: Y is exactly the gray image,
/// so no arithmetic is needed.
pub fn yuyv_to_gray(
    src: &[u8],
    stride: usize,
    width: u32,
    height: u32,
    dst: &mut [u8],
) -> Result<(), ConvertError> {
    check_destination(dst, width, height)?;
    let stride = checked_stride("YUYV", src, stride, width, height, 2)?;
    let row_pixels = width as usize;
    if row_pixels == 0 {
        return Ok(());
    }
    for (dst_row, src_row) in dst.chunks_exact_mut(row_pixels).zip(src.chunks(stride)) {
        for (gray, yuyv) in dst_row.iter_mut().zip(src_row.chunks_exact(2)) {
            *gray = yuyv[0];
        }
    }
    Ok(())
}

/// Decodes MJPEG frames to luma. Holds the decoder options so each frame only pays for the
/// decoder's own scratch (see the module docs).
#[derive(Debug, Clone, Copy)]
pub struct MjpegDecoder {
    options: DecoderOptions,
}

impl Default for MjpegDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl MjpegDecoder {
    pub fn new() -> Self {
        // Luma output skips colour conversion entirely; the size limits stop a corrupt header
        // from asking for a huge buffer.
        let options = DecoderOptions::default()
            .jpeg_set_out_colorspace(ColorSpace::Luma)
            .set_max_width(16384)
            .set_max_height(16384);
        Self { options }
    }

    /// Decodes one JPEG (with or without Huffman tables, as USB cameras send them) of exactly
    /// `width` x `height` into `dst`.
    pub fn decode_into(
        &self,
        jpeg: &[u8],
        width: u32,
        height: u32,
        dst: &mut [u8],
    ) -> Result<(), ConvertError> {
        check_destination(dst, width, height)?;
        let mut decoder = JpegDecoder::new_with_options(ZCursor::new(jpeg), self.options);
        decoder
            .decode_headers()
            .map_err(|e| ConvertError::Jpeg(e.to_string()))?;
        let (got_width, got_height) = decoder.dimensions().unwrap_or((0, 0));
        if got_width != width as usize || got_height != height as usize {
            return Err(ConvertError::JpegSize {
                width,
                height,
                got_width,
                got_height,
            });
        }
        decoder
            .decode_into(dst)
            .map_err(|e| ConvertError::Jpeg(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_format_names_round_trip_and_unknown_ones_list_the_known() {
        for format in [PixelFormat::Grey, PixelFormat::Yuyv, PixelFormat::Mjpeg] {
            assert_eq!(format.name().parse(), Ok(format));
        }
        let error = "RGB3".parse::<PixelFormat>().unwrap_err();
        assert!(
            error.contains("`RGB3`") && error.contains("GREY"),
            "{error}"
        );
    }

    #[test]
    fn grey_copy_drops_row_padding() {
        // 3x2 image, stride 5 (2 bytes of padding per row), last row unpadded.
        let src = [1, 2, 3, 99, 99, 4, 5, 6];
        let mut dst = [0; 6];
        grey_to_gray(&src, 5, 3, 2, &mut dst).unwrap();
        assert_eq!(dst, [1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn grey_zero_stride_means_packed() {
        let src = [1, 2, 3, 4];
        let mut dst = [0; 4];
        grey_to_gray(&src, 0, 2, 2, &mut dst).unwrap();
        assert_eq!(dst, src);
    }

    #[test]
    fn yuyv_keeps_luma_bytes() {
        // 2x2 YUYV, stride 6 (2 padding bytes on the first row).
        let src = [10, 128, 20, 128, 0, 0, 30, 128, 40, 128];
        let mut dst = [0; 4];
        yuyv_to_gray(&src, 6, 2, 2, &mut dst).unwrap();
        assert_eq!(dst, [10, 20, 30, 40]);
    }

    #[test]
    fn short_driver_buffer_is_an_error_not_a_panic() {
        let src = [0; 7];
        let mut dst = [0; 4];
        let error = yuyv_to_gray(&src, 4, 2, 2, &mut dst).unwrap_err();
        assert!(
            matches!(
                error,
                ConvertError::ShortBuffer {
                    needed: 8,
                    got: 7,
                    ..
                }
            ),
            "{error}"
        );
    }

    #[test]
    fn stride_smaller_than_a_row_is_rejected() {
        let src = [0; 16];
        let mut dst = [0; 4];
        let error = yuyv_to_gray(&src, 3, 2, 2, &mut dst).unwrap_err();
        assert!(
            matches!(error, ConvertError::StrideTooSmall { .. }),
            "{error}"
        );
    }

    #[test]
    fn wrong_destination_size_is_rejected() {
        let mut dst = [0; 3];
        let error = grey_to_gray(&[0; 4], 2, 2, 2, &mut dst).unwrap_err();
        assert!(matches!(
            error,
            ConvertError::DestinationSize {
                needed: 4,
                got: 3,
                ..
            }
        ));
    }

    fn encode_jpeg(width: u32, height: u32) -> (Vec<u8>, Vec<u8>) {
        let gray: Vec<u8> = (0..width * height)
            .map(|i| ((i % width) * 255 / width) as u8)
            .collect();
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode(&gray, width, height, image::ExtendedColorType::L8)
            .unwrap();
        (gray, jpeg)
    }

    #[test]
    fn mjpeg_decodes_to_luma_close_to_the_source() {
        let (gray, jpeg) = encode_jpeg(64, 48);
        let mut dst = vec![0; 64 * 48];
        MjpegDecoder::new()
            .decode_into(&jpeg, 64, 48, &mut dst)
            .unwrap();
        let max_error = gray
            .iter()
            .zip(&dst)
            .map(|(&a, &b)| a.abs_diff(b))
            .max()
            .unwrap();
        assert!(max_error <= 8, "max error {max_error}");
    }

    #[test]
    fn mjpeg_of_another_size_is_rejected() {
        let (_, jpeg) = encode_jpeg(32, 16);
        let mut dst = vec![0; 64 * 48];
        let error = MjpegDecoder::new()
            .decode_into(&jpeg, 64, 48, &mut dst)
            .unwrap_err();
        assert!(
            matches!(
                error,
                ConvertError::JpegSize {
                    got_width: 32,
                    got_height: 16,
                    ..
                }
            ),
            "{error}"
        );
    }

    #[test]
    fn corrupt_mjpeg_is_an_error() {
        let mut dst = vec![0; 16];
        let error = MjpegDecoder::new()
            .decode_into(&[0xff, 0xd8, 0x00, 0x01], 4, 4, &mut dst)
            .unwrap_err();
        assert!(matches!(error, ConvertError::Jpeg(_)), "{error}");
    }
}
