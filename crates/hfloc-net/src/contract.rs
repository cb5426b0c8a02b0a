//! The model contract (see the crate README): which outputs a model carries and their shapes.

use std::path::Path;

use crate::NetError;

/// How a model reports keypoint scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeypointLayout {
    /// `[1, 65, H/8, W/8]` SuperPoint-style cell logits (64 pixels of an 8×8 cell + dustbin).
    Cells { cells_h: usize, cells_w: usize },
    /// `[1, 1, H, W]` full-resolution scores in `[0, 1]`.
    Dense,
}

/// Where each contract output sits in the model's output list, with its verified shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputLayout {
    pub height: usize,
    pub width: usize,
    /// Output index and layout of `keypoint_scores`.
    pub keypoints: Option<(usize, KeypointLayout)>,
    /// Output index, descriptor dimension and stride of `local_descriptors`.
    pub local: Option<(usize, usize, usize)>,
    /// Output index and dimension of `global_descriptor`.
    pub global: Option<(usize, usize)>,
}

pub(crate) const KEYPOINTS: &str = "keypoint_scores";
pub(crate) const LOCAL: &str = "local_descriptors";
pub(crate) const GLOBAL: &str = "global_descriptor";
const CELL: usize = 8;

impl OutputLayout {
    /// Checks named output shapes against the contract for an `height`×`width` input.
    pub fn from_outputs(
        path: &Path,
        height: usize,
        width: usize,
        outputs: &[(String, Vec<usize>)],
    ) -> Result<Self, NetError> {
        let err = |message: String| NetError::Contract {
            path: path.to_path_buf(),
            message,
        };
        let mut layout = OutputLayout {
            height,
            width,
            keypoints: None,
            local: None,
            global: None,
        };
        for (index, (name, shape)) in outputs.iter().enumerate() {
            match name.as_str() {
                KEYPOINTS => {
                    let kind = match shape.as_slice() {
                        [1, 65, h, w] if *h * CELL == height && *w * CELL == width => {
                            KeypointLayout::Cells {
                                cells_h: *h,
                                cells_w: *w,
                            }
                        }
                        [1, 1, h, w] if *h == height && *w == width => KeypointLayout::Dense,
                        _ => {
                            return Err(err(format!(
                                "output `{KEYPOINTS}` has shape {shape:?}, expected [1, 65, {}, {}] \
                                 (cell logits) or [1, 1, {height}, {width}] (dense scores)",
                                height / CELL,
                                width / CELL
                            )));
                        }
                    };
                    layout.keypoints = Some((index, kind));
                }
                LOCAL => {
                    let [1, dim, h, w] = shape.as_slice() else {
                        return Err(err(format!(
                            "output `{LOCAL}` has rank {} (shape {shape:?}), expected [1, D, H/s, W/s]",
                            shape.len()
                        )));
                    };
                    if *h == 0
                        || *w == 0
                        || !height.is_multiple_of(*h)
                        || !width.is_multiple_of(*w)
                        || height / h != width / w
                    {
                        return Err(err(format!(
                            "output `{LOCAL}` has shape {shape:?}: the input {height}x{width} is not an \
                             integer stride of it in both axes (expected [1, D, {height}/s, {width}/s])"
                        )));
                    }
                    layout.local = Some((index, *dim, height / h));
                }
                GLOBAL => {
                    let [1, dim] = shape.as_slice() else {
                        return Err(err(format!(
                            "output `{GLOBAL}` has shape {shape:?}, expected [1, G]"
                        )));
                    };
                    layout.global = Some((index, *dim));
                }
                other => {
                    return Err(err(format!(
                        "unexpected output `{other}`; the contract allows `{KEYPOINTS}`, `{LOCAL}`, `{GLOBAL}`"
                    )));
                }
            }
        }
        match (layout.keypoints.is_some(), layout.local.is_some()) {
            (true, false) => {
                return Err(err(format!(
                    "output `{LOCAL}` is missing: `{KEYPOINTS}` needs it"
                )));
            }
            (false, true) => {
                return Err(err(format!(
                    "output `{KEYPOINTS}` is missing: `{LOCAL}` needs it"
                )));
            }
            _ => {}
        }
        if layout.local.is_none() && layout.global.is_none() {
            return Err(err(format!(
                "carries none of the contract outputs `{KEYPOINTS}`+`{LOCAL}` or `{GLOBAL}`"
            )));
        }
        Ok(layout)
    }

    pub fn has_local(&self) -> bool {
        self.local.is_some()
    }

    pub fn has_global(&self) -> bool {
        self.global.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outputs(list: &[(&str, &[usize])]) -> Vec<(String, Vec<usize>)> {
        list.iter()
            .map(|(n, s)| (n.to_string(), s.to_vec()))
            .collect()
    }

    fn check(list: &[(&str, &[usize])]) -> Result<OutputLayout, NetError> {
        OutputLayout::from_outputs(Path::new("m.onnx"), 240, 320, &outputs(list))
    }

    #[test]
    fn hfnet_outputs_are_recognised_with_stride_eight() {
        let layout = check(&[
            ("keypoint_scores", &[1, 65, 30, 40]),
            ("local_descriptors", &[1, 128, 30, 40]),
            ("global_descriptor", &[1, 1024]),
        ])
        .unwrap();
        assert_eq!(
            layout.keypoints,
            Some((
                0,
                KeypointLayout::Cells {
                    cells_h: 30,
                    cells_w: 40
                }
            ))
        );
        assert_eq!(layout.local, Some((1, 128, 8)));
        assert_eq!(layout.global, Some((2, 1024)));
    }

    #[test]
    fn dense_teacher_outputs_have_stride_one() {
        let layout = check(&[
            ("keypoint_scores", &[1, 1, 240, 320]),
            ("local_descriptors", &[1, 128, 240, 320]),
        ])
        .unwrap();
        assert_eq!(layout.keypoints, Some((0, KeypointLayout::Dense)));
        assert_eq!(layout.local, Some((1, 128, 1)));
        assert!(!layout.has_global());
    }

    #[test]
    fn global_only_model_is_accepted() {
        assert!(
            check(&[("global_descriptor", &[1, 4096])])
                .unwrap()
                .has_global()
        );
    }

    #[test]
    fn missing_descriptors_name_the_output() {
        let e = check(&[("keypoint_scores", &[1, 65, 30, 40])])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("local_descriptors") && e.contains("missing"),
            "{e}"
        );
    }

    #[test]
    fn wrong_rank_names_output_and_expected_shape() {
        let e = check(&[("global_descriptor", &[1, 16, 1, 1])])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("global_descriptor") && e.contains("[1, G]"),
            "{e}"
        );
    }

    #[test]
    fn non_divisible_stride_is_refused() {
        let e = check(&[
            ("keypoint_scores", &[1, 65, 30, 40]),
            ("local_descriptors", &[1, 128, 7, 40]),
        ])
        .unwrap_err()
        .to_string();
        assert!(e.contains("stride"), "{e}");
    }

    #[test]
    fn unknown_output_is_refused() {
        let e = check(&[("logits", &[1, 1000])]).unwrap_err().to_string();
        assert!(e.contains("logits"), "{e}");
    }
}
