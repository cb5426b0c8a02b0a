//! COLMAP's binary encoding (little-endian, as written by `colmap model_converter` and the
//! mapper). Layouts, per file, after a `u64` record count:
//!
//! - `cameras.bin`: `u32 camera_id, i32 model_id, u64 width, u64 height, f64 params[n]`, where
//!   `n` comes from the model id (hence unknown ids cannot be skipped).
//! - `images.bin`: `u32 image_id, f64 qw qx qy qz, f64 tx ty tz, u32 camera_id,
//!   name bytes + NUL, u64 num_points2d, (f64 x, f64 y, u64 point3d_id)[num_points2d]` with
//!   `u64::MAX` meaning "no 3D point".
//! - `points3D.bin`: `u64 point3d_id, f64 x y z, u8 r g b, f64 error, u64 track_length,
//!   (u32 image_id, u32 point2d_idx)[track_length]`.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use super::{
    ColmapCamera, ColmapError, ColmapImage, ColmapModel, ColmapPoint3D, Location, Problem,
    camera_model_by_id, camera_model_by_name,
};

/// COLMAP's `kInvalidPoint3DId`.
const INVALID_POINT3D_ID: u64 = u64::MAX;

/// A bounds-checked little-endian reader that knows its byte offset, for error messages.
struct Cursor<'a> {
    file: &'a Path,
    bytes: &'a [u8],
    offset: usize,
}

impl<'a> Cursor<'a> {
    fn error_at(&self, offset: usize, problem: Problem) -> ColmapError {
        ColmapError::invalid(self.file, Location::Byte(offset as u64), problem)
    }

    fn remaining(&self) -> usize {
        self.bytes.len() - self.offset
    }

    fn take(&mut self, len: usize, what: &'static str) -> Result<&'a [u8], ColmapError> {
        if self.remaining() < len {
            return Err(self.error_at(
                self.offset,
                Problem::Truncated {
                    what,
                    needed: len as u64,
                    available: self.remaining() as u64,
                },
            ));
        }
        let bytes = &self.bytes[self.offset..self.offset + len];
        self.offset += len;
        Ok(bytes)
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], ColmapError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    fn u8(&mut self, what: &'static str) -> Result<u8, ColmapError> {
        Ok(self.array::<1>(what)?[0])
    }

    fn u32(&mut self, what: &'static str) -> Result<u32, ColmapError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    fn i32(&mut self, what: &'static str) -> Result<i32, ColmapError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }

    fn u64(&mut self, what: &'static str) -> Result<u64, ColmapError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// A finite `f64`; NaN or infinity is reported as a bad number at its offset.
    fn f64(&mut self, what: &'static str) -> Result<f64, ColmapError> {
        let at = self.offset;
        let value = f64::from_le_bytes(self.array(what)?);
        if value.is_finite() {
            Ok(value)
        } else {
            Err(self.error_at(
                at,
                Problem::BadNumber {
                    field: what,
                    text: value.to_string(),
                    expected: "finite f64",
                },
            ))
        }
    }

    /// A record count; capacity is capped by what the remaining bytes can hold so a corrupt
    /// count cannot make us allocate terabytes before the truncation is noticed.
    fn count(
        &mut self,
        what: &'static str,
        min_record_len: usize,
    ) -> Result<(u64, usize), ColmapError> {
        let count = self.u64(what)?;
        let capacity = (count as usize).min(self.remaining() / min_record_len.max(1));
        Ok((count, capacity))
    }

    /// A count that must also fit in a `u32`-sized record or the file is unusable.
    fn u64_as_u32(&mut self, what: &'static str) -> Result<u32, ColmapError> {
        let at = self.offset;
        let value = self.u64(what)?;
        u32::try_from(value).map_err(|_| {
            self.error_at(
                at,
                Problem::BadNumber {
                    field: what,
                    text: value.to_string(),
                    expected: "value below 2^32",
                },
            )
        })
    }

    fn finish(&self) -> Result<(), ColmapError> {
        if self.remaining() == 0 {
            Ok(())
        } else {
            Err(self.error_at(
                self.offset,
                Problem::TrailingBytes {
                    count: self.remaining() as u64,
                },
            ))
        }
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, ColmapError> {
    std::fs::read(path).map_err(|e| ColmapError::io(path, e))
}

/// Reads `cameras.bin`. Every COLMAP model id is accepted with its parameter count; an id
/// COLMAP does not define is an error because its record length is unknown.
pub fn read_cameras_bin(
    path: impl AsRef<Path>,
) -> Result<BTreeMap<u32, ColmapCamera>, ColmapError> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    let mut c = Cursor {
        file: path,
        bytes: &bytes,
        offset: 0,
    };
    let (count, _) = c.count("camera count", 24)?;
    let mut cameras = BTreeMap::new();
    for _ in 0..count {
        let record_at = c.offset;
        let id = c.u32("camera_id")?;
        let model_at = c.offset;
        let model_id = c.i32("model_id")?;
        let model = camera_model_by_id(model_id).ok_or_else(|| {
            c.error_at(
                model_at,
                Problem::UnknownModel {
                    model: format!("id {model_id}"),
                },
            )
        })?;
        let width = c.u64_as_u32("width")?;
        let height = c.u64_as_u32("height")?;
        let params = (0..model.num_params)
            .map(|_| c.f64("params"))
            .collect::<Result<_, _>>()?;
        let camera = ColmapCamera {
            id,
            model: model.name.to_owned(),
            width,
            height,
            params,
        };
        if cameras.insert(id, camera).is_some() {
            return Err(c.error_at(
                record_at,
                Problem::DuplicateId {
                    what: "camera",
                    id: u64::from(id),
                },
            ));
        }
    }
    c.finish()?;
    Ok(cameras)
}

/// Reads `images.bin`.
pub fn read_images_bin(path: impl AsRef<Path>) -> Result<Vec<ColmapImage>, ColmapError> {
    Ok(read_images_bin_located(path.as_ref())?
        .into_iter()
        .map(|(image, _)| image)
        .collect())
}

pub(super) fn read_images_bin_located(
    path: &Path,
) -> Result<Vec<(ColmapImage, Location)>, ColmapError> {
    let bytes = read_bytes(path)?;
    let mut c = Cursor {
        file: path,
        bytes: &bytes,
        offset: 0,
    };
    let (count, capacity) = c.count("image count", 73)?;
    let mut images = Vec::with_capacity(capacity);
    for _ in 0..count {
        let record_at = c.offset;
        let id = c.u32("image_id")?;
        let qvec = [c.f64("qw")?, c.f64("qx")?, c.f64("qy")?, c.f64("qz")?];
        let tvec = [c.f64("tx")?, c.f64("ty")?, c.f64("tz")?];
        let camera_id = c.u32("camera_id")?;
        let name_at = c.offset;
        let name_len = c.bytes[c.offset..]
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| {
                c.error_at(
                    name_at,
                    Problem::Truncated {
                        what: "image name (no NUL terminator)",
                        needed: c.remaining() as u64 + 1,
                        available: c.remaining() as u64,
                    },
                )
            })?;
        let name_bytes = c.take(name_len + 1, "image name")?;
        let name = std::str::from_utf8(&name_bytes[..name_len])
            .map_err(|_| c.error_at(name_at, Problem::BadName("is not UTF-8")))?;
        if name.is_empty() {
            return Err(c.error_at(name_at, Problem::BadName("is empty")));
        }
        let (num_points, capacity) = c.count("num_points2D", 24)?;
        let mut points2d = Vec::with_capacity(capacity);
        for _ in 0..num_points {
            let xy = [c.f64("point2D x")?, c.f64("point2D y")?];
            let point3d_id = c.u64("point3D_id")?;
            points2d.push((xy, (point3d_id != INVALID_POINT3D_ID).then_some(point3d_id)));
        }
        let image = ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name: name.to_owned(),
            points2d,
        };
        images.push((image, Location::Byte(record_at as u64)));
    }
    c.finish()?;
    Ok(images)
}

/// Reads `points3D.bin`.
pub fn read_points3d_bin(path: impl AsRef<Path>) -> Result<Vec<ColmapPoint3D>, ColmapError> {
    Ok(read_points3d_bin_located(path.as_ref())?
        .into_iter()
        .map(|(point, _)| point)
        .collect())
}

pub(super) fn read_points3d_bin_located(
    path: &Path,
) -> Result<Vec<(ColmapPoint3D, Location)>, ColmapError> {
    let bytes = read_bytes(path)?;
    let mut c = Cursor {
        file: path,
        bytes: &bytes,
        offset: 0,
    };
    let (count, capacity) = c.count("point count", 51)?;
    let mut points = Vec::with_capacity(capacity);
    for _ in 0..count {
        let record_at = c.offset;
        let id = c.u64("point3D_id")?;
        let xyz = [c.f64("x")?, c.f64("y")?, c.f64("z")?];
        let rgb = [c.u8("r")?, c.u8("g")?, c.u8("b")?];
        let error = c.f64("error")?;
        let (track_len, capacity) = c.count("track_length", 8)?;
        let mut track = Vec::with_capacity(capacity);
        for _ in 0..track_len {
            track.push((c.u32("track image_id")?, c.u32("track point2D_idx")?));
        }
        points.push((
            ColmapPoint3D {
                id,
                xyz,
                rgb,
                error,
                track,
            },
            Location::Byte(record_at as u64),
        ));
    }
    c.finish()?;
    Ok(points)
}

/// Writes `model` as `cameras.bin`, `images.bin` and `points3D.bin` in `dir` (created if
/// needed), byte-compatible with COLMAP. Used to round-trip models in tests and to convert
/// text models for tools that only read binary.
pub fn write_model_binary(dir: impl AsRef<Path>, model: &ColmapModel) -> Result<(), ColmapError> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).map_err(|e| ColmapError::io(dir, e))?;

    let mut cameras = Vec::new();
    put_u64(&mut cameras, model.cameras.len() as u64);
    for camera in model.cameras.values() {
        let path = dir.join("cameras.bin");
        let info = camera_model_by_name(&camera.model).ok_or_else(|| {
            ColmapError::invalid(
                &path,
                Location::Byte(cameras.len() as u64),
                Problem::UnknownModel {
                    model: camera.model.clone(),
                },
            )
        })?;
        if camera.params.len() != info.num_params {
            return Err(ColmapError::invalid(
                &path,
                Location::Byte(cameras.len() as u64),
                Problem::WrongFieldCount {
                    what: "camera parameters",
                    expected: format!("{} for {}", info.num_params, info.name),
                    found: camera.params.len(),
                },
            ));
        }
        cameras.extend_from_slice(&camera.id.to_le_bytes());
        cameras.extend_from_slice(&info.id.to_le_bytes());
        put_u64(&mut cameras, u64::from(camera.width));
        put_u64(&mut cameras, u64::from(camera.height));
        camera.params.iter().for_each(|&p| put_f64(&mut cameras, p));
    }

    let mut images = Vec::new();
    put_u64(&mut images, model.images.len() as u64);
    for image in &model.images {
        images.extend_from_slice(&image.id.to_le_bytes());
        image
            .qvec
            .iter()
            .chain(&image.tvec)
            .for_each(|&v| put_f64(&mut images, v));
        images.extend_from_slice(&image.camera_id.to_le_bytes());
        images.extend_from_slice(image.name.as_bytes());
        images.push(0);
        put_u64(&mut images, image.points2d.len() as u64);
        for (xy, point3d_id) in &image.points2d {
            put_f64(&mut images, xy[0]);
            put_f64(&mut images, xy[1]);
            put_u64(&mut images, point3d_id.unwrap_or(INVALID_POINT3D_ID));
        }
    }

    let mut points = Vec::new();
    put_u64(&mut points, model.points3d.len() as u64);
    for point in &model.points3d {
        put_u64(&mut points, point.id);
        point.xyz.iter().for_each(|&v| put_f64(&mut points, v));
        points.extend_from_slice(&point.rgb);
        put_f64(&mut points, point.error);
        put_u64(&mut points, point.track.len() as u64);
        for (image_id, point2d_idx) in &point.track {
            points.extend_from_slice(&image_id.to_le_bytes());
            points.extend_from_slice(&point2d_idx.to_le_bytes());
        }
    }

    for (name, bytes) in [
        ("cameras.bin", cameras),
        ("images.bin", images),
        ("points3D.bin", points),
    ] {
        let path = dir.join(name);
        std::fs::File::create(&path)
            .and_then(|mut file| file.write_all(&bytes))
            .map_err(|e| ColmapError::io(&path, e))?;
    }
    Ok(())
}

fn put_u64(out: &mut Vec<u8>, value: u64) {
    out.extend_from_slice(&value.to_le_bytes());
}

fn put_f64(out: &mut Vec<u8>, value: f64) {
    out.extend_from_slice(&value.to_le_bytes());
}
