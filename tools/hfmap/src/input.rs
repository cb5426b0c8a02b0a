//! Reading the inputs of a build: COLMAP models (text or binary), image folders and reference
//! lists, one or several scenes.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use hfloc_core::camera::Camera;
use hfloc_core::pose::Pose;
use hfloc_map::map::MapCamera;
use hfloc_map::{read_model, read_name_list};

use crate::error::BuildError;
use crate::geometry::View;

/// Where one scene's inputs are.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SceneSource {
    /// Scene name; prefixes image names (`<name>/<image>`) when a map holds several scenes.
    pub name: String,
    /// Folder with `cameras`, `images` and `points3D` as `.txt` or `.bin`.
    pub colmap_dir: PathBuf,
    /// Folder the model's image names are relative to.
    pub images_dir: PathBuf,
    /// One image name per line; `None` takes every image of the model.
    pub references: Option<PathBuf>,
}

/// File name of the reference list in a dataset folder.
pub const DATASET_REFERENCES: &str = "references.txt";
/// Image folder of a dataset folder.
pub const DATASET_IMAGES: &str = "images";

impl SceneSource {
    /// A dataset folder as in `/work/shared/datasets/*/*`: the COLMAP model at its top level,
    /// `images/`, and `references.txt` (optional: without it every image is a reference).
    pub fn dataset(dir: &Path) -> Result<Self, BuildError> {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| BuildError::UnnamedScene {
                dir: dir.to_path_buf(),
            })?;
        let references = dir.join(DATASET_REFERENCES);
        Ok(SceneSource {
            name,
            colmap_dir: dir.to_path_buf(),
            images_dir: dir.join(DATASET_IMAGES),
            references: references.is_file().then_some(references),
        })
    }
}

/// One reference image of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceImage {
    /// Name in the map (`<scene>/<image>` in a multi-scene map).
    pub name: String,
    /// Name in the COLMAP model.
    pub colmap_name: String,
    pub path: PathBuf,
    /// Index into [`ReferenceSet::cameras`].
    pub camera: u32,
    pub colmap_camera_id: u32,
    /// World-to-camera pose as the model gives it (`w x y z`, translation).
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub view: View,
}

/// All reference images of a build, in map order (scene by scene, each in reference-list
/// order), with the cameras they use (kept per scene: two scenes' camera 1 stay distinct).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceSet {
    pub scenes: Vec<String>,
    pub cameras: Vec<MapCamera>,
    pub images: Vec<ReferenceImage>,
    /// 3D points the COLMAP models carried; the compiler triangulates its own (see README).
    pub model_points: usize,
}

impl ReferenceSet {
    pub fn views(&self) -> Vec<View> {
        self.images.iter().map(|image| image.view).collect()
    }
}

/// Reads every scene and checks that each reference exists in its model and on disk.
/// With more than one scene, image names are prefixed with the scene name.
pub fn load_references(sources: &[SceneSource]) -> Result<ReferenceSet, BuildError> {
    let prefix = sources.len() > 1;
    let mut seen_names: BTreeMap<&str, &Path> = BTreeMap::new();
    for source in sources {
        // Names prefix image names in a joint map, so they must be unique.
        if let Some(first) = seen_names.insert(&source.name, &source.colmap_dir) {
            return Err(BuildError::DuplicateSceneName {
                name: source.name.clone(),
                first: first.to_path_buf(),
                second: source.colmap_dir.clone(),
            });
        }
    }
    let mut set = ReferenceSet {
        scenes: Vec::new(),
        cameras: Vec::new(),
        images: Vec::new(),
        model_points: 0,
    };
    for (scene_index, source) in sources.iter().enumerate() {
        let scene = u32::try_from(scene_index).map_err(|_| BuildError::TooMany {
            what: "scenes",
            count: sources.len(),
        })?;
        load_scene(source, scene, prefix, &mut set)?;
        set.scenes.push(source.name.clone());
    }
    Ok(set)
}

fn load_scene(
    source: &SceneSource,
    scene: u32,
    prefix: bool,
    set: &mut ReferenceSet,
) -> Result<(), BuildError> {
    let model = read_model(&source.colmap_dir)?;
    set.model_points += model.points3d.len();
    let names: Vec<String> = match &source.references {
        Some(list) => read_name_list(list)?,
        None => model
            .images
            .iter()
            .map(|image| image.name.clone())
            .collect(),
    };
    if names.is_empty() {
        return Err(BuildError::NoReferences {
            source_dir: source
                .references
                .clone()
                .unwrap_or(source.colmap_dir.clone()),
        });
    }
    let index = model.image_name_index();
    let list_path = || {
        source
            .references
            .clone()
            .unwrap_or_else(|| source.colmap_dir.clone())
    };
    let mut unique = HashSet::with_capacity(names.len());
    // COLMAP camera id -> index into set.cameras, for this scene only.
    let mut camera_index: BTreeMap<u32, u32> = BTreeMap::new();
    for name in &names {
        if !unique.insert(name.as_str()) {
            return Err(BuildError::DuplicateReference {
                list: list_path(),
                name: name.clone(),
            });
        }
        let Some(&position) = index.get(name.as_str()) else {
            return Err(BuildError::UnknownReference {
                list: list_path(),
                name: name.clone(),
                model: source.colmap_dir.clone(),
            });
        };
        let image = &model.images[position];
        // read_model has checked that every image's camera exists; this is only defensive.
        let Some(colmap_camera) = model.camera_of(image) else {
            return Err(BuildError::MissingCamera {
                model: source.colmap_dir.clone(),
                name: name.clone(),
                camera_id: image.camera_id,
            });
        };
        let camera = Camera::from_colmap(
            &colmap_camera.model,
            colmap_camera.width,
            colmap_camera.height,
            &colmap_camera.params,
        )
        .map_err(|e| BuildError::Camera {
            model: source.colmap_dir.clone(),
            camera_id: image.camera_id,
            source: e,
        })?;
        let pose = Pose::from_colmap(image.qvec, image.tvec).map_err(|e| BuildError::Pose {
            model: source.colmap_dir.clone(),
            name: name.clone(),
            source: e,
        })?;
        let camera_slot = match camera_index.get(&image.camera_id) {
            Some(&slot) => slot,
            None => {
                let slot = u32::try_from(set.cameras.len()).map_err(|_| BuildError::TooMany {
                    what: "cameras",
                    count: set.cameras.len(),
                })?;
                set.cameras.push(MapCamera {
                    model: colmap_camera.model.clone(),
                    width: colmap_camera.width,
                    height: colmap_camera.height,
                    params: colmap_camera.params.clone(),
                });
                camera_index.insert(image.camera_id, slot);
                slot
            }
        };
        let path = source.images_dir.join(name);
        if !path.is_file() {
            return Err(BuildError::MissingImage {
                name: name.clone(),
                path,
            });
        }
        set.images.push(ReferenceImage {
            name: if prefix {
                format!("{}/{}", source.name, name)
            } else {
                name.clone()
            },
            colmap_name: name.clone(),
            path,
            camera: camera_slot,
            colmap_camera_id: image.camera_id,
            qvec: image.qvec,
            tvec: image.tvec,
            view: View {
                camera,
                pose,
                scene,
            },
        });
    }
    Ok(())
}
