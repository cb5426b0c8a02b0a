//! The sharded build: the stages of [`crate::stages`] run as separate processes (one Slurm
//! array task per shard) with files in a run folder on storage every node sees:
//!
//! ```text
//! <run>/run.toml                               plan: sources, settings, model hash, image list hash
//! <run>/features/features-IIII-of-NNNN.bin    extraction of references [I·n/N, (I+1)·n/N)
//! <run>/pairs.bin                              pair selection (needs every image's global descriptor)
//! <run>/matches/matches-JJJJ-of-MMMM.bin      matching + verification of pairs [J·p/M, (J+1)·p/M)
//! <out>                                        the reduce: tracks, points, map and build report
//! ```
//!
//! The plan fixes the shard counts, so every stage knows which files to expect. Each shard file
//! ([`crate::shard`]) records what it was made from; a stage refuses a file of another run,
//! naming it and the field that differs, and a rerun skips the shards already complete. Every
//! stage computes exactly what the one-process build computes, in the same order, so the map
//! is byte-identical to [`crate::build_map`]'s.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use hfloc_map::map::DescriptorEncoding;
use hfloc_net::DetectorConfig;
use hfloc_runtime::settings::ExtractorSettings;
use serde::{Deserialize, Serialize};
use xxhash_rust::xxh3::Xxh3Default;

use crate::assemble::{AssembleSettings, tool_version};
use crate::error::BuildError;
use crate::extract::{Extraction, FeatureSet, ImageFeatures};
use crate::input::{ReferenceSet, SceneSource};
use crate::pairs::{ImagePair, PairParams};
use crate::pipeline::{BuildConfig, load_and_log_references};
use crate::report::{BuildReport, StageSeconds};
use crate::shard::{
    Provenance, ShardKind, decode_features, decode_matches, decode_pairs, encode_features,
    encode_matches, encode_pairs, read_shard, shard_path, write_shard,
};
use crate::stages::{
    StageProgress, bearings_stage, extract_stage, match_stage, pairs_stage, reduce_stage,
    thread_pool,
};
use crate::triangulation::TriangulationParams;
use crate::verify::{MatchParams, PairMatches};

/// The run manifest's file name in a run folder.
pub const MANIFEST: &str = "run.toml";
/// Version of the run folder's layout and manifest.
pub const RUN_FORMAT: u32 = 3;
const FEATURES_DIR: &str = "features";
const MATCHES_DIR: &str = "matches";
const PAIRS_FILE: &str = "pairs.bin";

/// The extractor settings as the manifest records them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtractorEntry {
    pub model: PathBuf,
    pub global_model: Option<PathBuf>,
    pub width: usize,
    pub height: usize,
    pub global_width: usize,
    pub global_height: usize,
    pub nms_radius: usize,
    pub max_keypoints: usize,
    pub threshold: f32,
    pub border: usize,
    pub subpixel: bool,
    pub exposure_target: f32,
}

impl ExtractorEntry {
    fn of(s: &ExtractorSettings) -> Self {
        ExtractorEntry {
            model: s.model.clone(),
            global_model: s.global_model.clone(),
            width: s.local.width,
            height: s.local.height,
            global_width: s.global.width,
            global_height: s.global.height,
            nms_radius: s.detector.nms_radius,
            max_keypoints: s.detector.max_keypoints,
            threshold: s.detector.threshold,
            border: s.detector.border,
            subpixel: s.detector.subpixel,
            exposure_target: s.detector.exposure_target,
        }
    }

    fn settings(&self) -> ExtractorSettings {
        ExtractorSettings::new(
            self.model.clone(),
            self.global_model.clone(),
            (self.width, self.height),
            (self.global_width, self.global_height),
            DetectorConfig {
                nms_radius: self.nms_radius,
                max_keypoints: self.max_keypoints,
                threshold: self.threshold,
                border: self.border,
                subpixel: self.subpixel,
                exposure_target: self.exposure_target,
            },
        )
    }
}

/// `run.toml`: everything the stages need, written once by [`plan`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub tool_version: String,
    /// The map the reduce writes (its build report goes next to it).
    pub out: PathBuf,
    pub extract_shards: u32,
    pub match_shards: u32,
    pub images: usize,
    /// xxh3 of the reference list (names, paths, cameras, poses), hex.
    pub images_xxh3: String,
    /// xxh3 of the model file(s), hex.
    pub model_xxh3: String,
    /// `f16` or `i8`.
    pub descriptors: String,
    pub max_pca_dim: usize,
    /// [`crate::assemble::AssembleSettings::stand_in_cos`].
    pub stand_in_cos: f32,
    pub extractor: ExtractorEntry,
    pub pairs: PairParams,
    pub matching: MatchParams,
    pub triangulation: TriangulationParams,
    pub sources: Vec<SceneSource>,
}

/// Which shard of a stage a process runs: `I/N`, `I` from 0 to `N − 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSpec {
    pub index: u32,
    pub count: u32,
}

impl FromStr for ShardSpec {
    type Err = BuildError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |why: &str| BuildError::ShardSpec {
            spec: s.to_owned(),
            why: why.to_owned(),
        };
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| bad("expected I/N, e.g. 0/4"))?;
        let index: u32 = i.trim().parse().map_err(|_| bad("I is not a number"))?;
        let count: u32 = n.trim().parse().map_err(|_| bad("N is not a number"))?;
        if count == 0 || index >= count {
            return Err(bad("I must be in 0..N and N at least 1"));
        }
        Ok(ShardSpec { index, count })
    }
}

impl ShardSpec {
    /// The shard of a Slurm array task, from `SLURM_ARRAY_TASK_ID`, `_MIN`, `_STEP` and
    /// `_COUNT` (`env` looks a variable up): the task's position in the array, so
    /// `--array=1-4` and `--array=0-3` both give shards 0 to 3. `None` outside an array job.
    pub fn from_slurm(env: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, BuildError> {
        let Some(id) = env("SLURM_ARRAY_TASK_ID") else {
            return Ok(None);
        };
        let get = |name: &str, default: Option<u64>| -> Result<u64, BuildError> {
            let bad = |why: &str| BuildError::ShardSpec {
                spec: format!("{name}={}", env(name).unwrap_or_default()),
                why: why.to_owned(),
            };
            match env(name) {
                Some(v) => v.trim().parse().map_err(|_| bad("not a number")),
                None => default.ok_or_else(|| bad("not set, but SLURM_ARRAY_TASK_ID is")),
            }
        };
        let bad = |why: String| BuildError::ShardSpec {
            spec: format!("SLURM_ARRAY_TASK_ID={id}"),
            why,
        };
        let id: u64 = id.trim().parse().map_err(|_| bad("not a number".into()))?;
        let min = get("SLURM_ARRAY_TASK_MIN", Some(0))?;
        let step = get("SLURM_ARRAY_TASK_STEP", Some(1))?.max(1);
        let count = get("SLURM_ARRAY_TASK_COUNT", None)?;
        let offset = id
            .checked_sub(min)
            .ok_or_else(|| bad(format!("below SLURM_ARRAY_TASK_MIN={min}")))?;
        if !offset.is_multiple_of(step) {
            return Err(bad(format!("not on the array's step {step} from {min}")));
        }
        let index = offset / step;
        if count == 0 || index >= count {
            return Err(bad(format!(
                "position {index} is outside the array's {count} tasks"
            )));
        }
        let to_u32 = |v: u64| u32::try_from(v).map_err(|_| bad(format!("{v} is too large")));
        Ok(Some(ShardSpec {
            index: to_u32(index)?,
            count: to_u32(count)?,
        }))
    }
}

/// Items `[index·len/count, (index+1)·len/count)`: contiguous, in order, sizes within one.
pub fn shard_range(len: usize, index: u32, count: u32) -> Range<usize> {
    let at = |i: u32| (len as u128 * u128::from(i) / u128::from(count.max(1))) as usize;
    at(index)..at(index + 1)
}

fn hex(v: u64) -> String {
    format!("{v:016x}")
}

/// The settings a stage's output depends on, hashed through their TOML text (stable across
/// runs and machines): a later stage depends on the earlier stages' settings too.
#[derive(Debug, Serialize)]
struct StageSettings<'a> {
    tool_version: &'a str,
    extractor: &'a ExtractorEntry,
    pairs: Option<&'a PairParams>,
    matching: Option<&'a MatchParams>,
}

/// xxh3 of references `range`: names, files, cameras and poses, bit for bit.
pub fn image_list_xxh3(references: &ReferenceSet, range: Range<usize>) -> u64 {
    let mut h = Xxh3Default::new();
    for image in references.images.get(range).unwrap_or(&[]) {
        h.update(image.name.as_bytes());
        h.update(&[0]);
        h.update(image.path.as_os_str().as_encoded_bytes());
        h.update(&[0]);
        if let Some(camera) = references.cameras.get(image.camera as usize) {
            h.update(camera.model.as_bytes());
            h.update(&camera.width.to_le_bytes());
            h.update(&camera.height.to_le_bytes());
            for p in &camera.params {
                h.update(&p.to_bits().to_le_bytes());
            }
        }
        for v in image.qvec.iter().chain(&image.tvec) {
            h.update(&v.to_bits().to_le_bytes());
        }
        h.update(&image.view.scene.to_le_bytes());
    }
    h.digest()
}

/// xxh3 of the model file(s) the settings name.
pub fn model_xxh3(extractor: &ExtractorSettings) -> Result<u64, BuildError> {
    let file = |path: &Path| {
        hfloc_map::model_file_xxh3(path).map_err(|source| BuildError::WriteMap {
            path: path.to_path_buf(),
            source,
        })
    };
    let mut h = Xxh3Default::new();
    h.update(&file(&extractor.model)?.to_le_bytes());
    if let Some(global) = &extractor.global_model {
        h.update(&file(global)?.to_le_bytes());
    }
    Ok(h.digest())
}

fn encoding_name(e: DescriptorEncoding) -> &'static str {
    match e {
        DescriptorEncoding::F16 => "f16",
        DescriptorEncoding::I8 => "i8",
    }
}

fn canonical(path: &Path) -> Result<PathBuf, BuildError> {
    path.canonicalize().map_err(|e| BuildError::io(path, e))
}

/// Writes the run manifest for `config` into `dir` (created if needed), with absolute paths,
/// after checking that every reference exists. A run folder that already holds the same plan
/// is kept as is (a rerun); one holding another plan is refused, naming what differs.
pub fn plan(
    config: &BuildConfig,
    dir: &Path,
    extract_shards: u32,
    match_shards: u32,
) -> Result<Manifest, BuildError> {
    config.validate()?;
    if config.dry_run {
        return Err(BuildError::InvalidParameter {
            name: "dry-run",
            value: "on".into(),
            why: "a sharded build always writes its map",
        });
    }
    for (name, count) in [
        ("extract-shards", extract_shards),
        ("match-shards", match_shards),
    ] {
        if count == 0 {
            return Err(BuildError::InvalidParameter {
                name,
                value: "0".into(),
                why: "at least one shard is needed",
            });
        }
    }
    let mut extractor = config.extractor.clone();
    extractor.model = canonical(&extractor.model)?;
    extractor.global_model = extractor
        .global_model
        .as_deref()
        .map(canonical)
        .transpose()?;
    let sources = config
        .sources
        .iter()
        .map(|s| {
            Ok(SceneSource {
                name: s.name.clone(),
                colmap_dir: canonical(&s.colmap_dir)?,
                images_dir: canonical(&s.images_dir)?,
                references: s.references.as_deref().map(canonical).transpose()?,
            })
        })
        .collect::<Result<Vec<_>, BuildError>>()?;
    let out = std::path::absolute(&config.out).map_err(|e| BuildError::io(&config.out, e))?;
    let references = load_and_log_references(&sources)?;
    let manifest = Manifest {
        format: RUN_FORMAT,
        tool_version: tool_version(),
        out,
        extract_shards,
        match_shards,
        images: references.images.len(),
        images_xxh3: hex(image_list_xxh3(&references, 0..references.images.len())),
        model_xxh3: hex(model_xxh3(&extractor)?),
        descriptors: encoding_name(config.assemble.encoding).into(),
        max_pca_dim: config.assemble.max_pca_dim,
        stand_in_cos: config.assemble.stand_in_cos,
        extractor: ExtractorEntry::of(&extractor),
        pairs: config.pairs,
        matching: config.matching,
        triangulation: config.triangulation,
        sources,
    };
    let path = dir.join(MANIFEST);
    let manifest_error = |message: String| BuildError::Manifest {
        path: path.clone(),
        message,
    };
    let text = toml::to_string_pretty(&manifest)
        .map_err(|e| manifest_error(format!("serialising: {e}")))?;
    if path.is_file() {
        let existing = read_manifest(&path)?;
        if existing == manifest {
            log::info!("{} already holds this plan: kept", path.display());
            return Ok(manifest);
        }
        let table = |m: &Manifest| toml::Table::try_from(m).unwrap_or_default();
        let (old, new) = (table(&existing), table(&manifest));
        let differing: Vec<&str> = new
            .keys()
            .chain(old.keys())
            .filter(|k| old.get(*k) != new.get(*k))
            .map(String::as_str)
            .collect();
        return Err(manifest_error(format!(
            "the folder holds another run's plan (differing: {}); give this run its own folder",
            differing.join(", ")
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| BuildError::io(dir, e))?;
    hfloc_map::atomic::write_atomically(&path, text.as_bytes())
        .map_err(|e| BuildError::io(&e.path, e.source))?;
    log::info!(
        "planned {} images in {extract_shards} extraction shard(s) and {match_shards} matching \
         shard(s): {}",
        manifest.images,
        path.display()
    );
    Ok(manifest)
}

/// Reads a run manifest.
pub fn read_manifest(path: &Path) -> Result<Manifest, BuildError> {
    /// The one field every format has, read first so that an older run is named as such
    /// rather than by the first field it lacks.
    #[derive(Deserialize)]
    struct Format {
        format: u32,
    }
    let text = std::fs::read_to_string(path).map_err(|e| BuildError::io(path, e))?;
    let error = |message: String| BuildError::Manifest {
        path: path.to_path_buf(),
        message,
    };
    let Format { format } = toml::from_str(&text).map_err(|e| error(e.to_string()))?;
    if format != RUN_FORMAT {
        return Err(error(format!(
            "run format {format}, this hfmap reads {RUN_FORMAT}"
        )));
    }
    toml::from_str(&text).map_err(|e| error(e.to_string()))
}

/// An opened run folder: its manifest, the references it names (checked against the plan's
/// hash) and the model files (checked likewise).
#[derive(Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub config: BuildConfig,
    pub references: ReferenceSet,
    model_xxh3: u64,
    pool: rayon::ThreadPool,
}

impl Run {
    /// Opens `dir` to run a stage on `threads` worker threads.
    pub fn open(dir: &Path, threads: usize) -> Result<Run, BuildError> {
        let path = dir.join(MANIFEST);
        let manifest = read_manifest(&path)?;
        let manifest_error = |message: String| BuildError::Manifest {
            path: path.clone(),
            message,
        };
        let encoding = match manifest.descriptors.as_str() {
            "f16" => DescriptorEncoding::F16,
            "i8" => DescriptorEncoding::I8,
            other => return Err(manifest_error(format!("unknown descriptors {other:?}"))),
        };
        let config = BuildConfig {
            sources: manifest.sources.clone(),
            extractor: manifest.extractor.settings(),
            threads: threads.max(1),
            pairs: manifest.pairs,
            matching: manifest.matching,
            triangulation: manifest.triangulation,
            assemble: AssembleSettings {
                encoding,
                max_pca_dim: manifest.max_pca_dim,
                stand_in_cos: manifest.stand_in_cos,
            },
            out: manifest.out.clone(),
            progress: false,
            dry_run: false,
        };
        config.validate()?;
        let model = model_xxh3(&config.extractor)?;
        if hex(model) != manifest.model_xxh3 {
            return Err(manifest_error(format!(
                "the model file {} has hash {}, but the run was planned with {}: the file changed \
                 since the plan",
                config.extractor.model.display(),
                hex(model),
                manifest.model_xxh3
            )));
        }
        let references = load_and_log_references(&config.sources)?;
        let images = hex(image_list_xxh3(&references, 0..references.images.len()));
        if images != manifest.images_xxh3 {
            return Err(manifest_error(format!(
                "the reference images changed since the plan ({} images, list hash {images}; \
                 planned {}, {})",
                references.images.len(),
                manifest.images,
                manifest.images_xxh3
            )));
        }
        let pool = thread_pool(config.threads)?;
        Ok(Run {
            dir: dir.to_path_buf(),
            manifest,
            config,
            references,
            model_xxh3: model,
            pool,
        })
    }

    fn settings_xxh3(&self, kind: ShardKind) -> Result<u64, BuildError> {
        let m = &self.manifest;
        let settings = StageSettings {
            tool_version: &m.tool_version,
            extractor: &m.extractor,
            pairs: (kind != ShardKind::Features).then_some(&m.pairs),
            matching: (kind == ShardKind::Matches).then_some(&m.matching),
        };
        let text = toml::to_string(&settings).map_err(|e| BuildError::Manifest {
            path: self.dir.join(MANIFEST),
            message: format!("cannot serialise the settings: {e}"),
        })?;
        Ok(xxhash_rust::xxh3::xxh3_64(text.as_bytes()))
    }

    fn features_provenance(
        &self,
        index: u32,
    ) -> Result<(PathBuf, Provenance, Range<usize>), BuildError> {
        let count = self.manifest.extract_shards;
        let range = shard_range(self.references.images.len(), index, count);
        let provenance = Provenance {
            kind: ShardKind::Features,
            model_xxh3: self.model_xxh3,
            settings_xxh3: self.settings_xxh3(ShardKind::Features)?,
            input_xxh3: image_list_xxh3(&self.references, range.clone()),
            index,
            count,
        };
        let path = shard_path(&self.dir.join(FEATURES_DIR), "features", index, count);
        Ok((path, provenance, range))
    }

    fn pairs_provenance(&self) -> Result<(PathBuf, Provenance), BuildError> {
        let provenance = Provenance {
            kind: ShardKind::Pairs,
            model_xxh3: self.model_xxh3,
            settings_xxh3: self.settings_xxh3(ShardKind::Pairs)?,
            input_xxh3: image_list_xxh3(&self.references, 0..self.references.images.len()),
            index: 0,
            count: 1,
        };
        Ok((self.dir.join(PAIRS_FILE), provenance))
    }

    fn matches_provenance(
        &self,
        index: u32,
        pairs_xxh3: u64,
    ) -> Result<(PathBuf, Provenance), BuildError> {
        let count = self.manifest.match_shards;
        let provenance = Provenance {
            kind: ShardKind::Matches,
            model_xxh3: self.model_xxh3,
            settings_xxh3: self.settings_xxh3(ShardKind::Matches)?,
            input_xxh3: pairs_xxh3,
            index,
            count,
        };
        let path = shard_path(&self.dir.join(MATCHES_DIR), "matches", index, count);
        Ok((path, provenance))
    }

    /// The shards to run: the given one (which must agree with the plan's count), else all.
    fn shards(
        &self,
        stage: &'static str,
        planned: u32,
        shard: Option<ShardSpec>,
    ) -> Result<Vec<u32>, BuildError> {
        match shard {
            None => Ok((0..planned).collect()),
            Some(s) if s.count == planned => Ok(vec![s.index]),
            Some(s) => Err(BuildError::ShardSpec {
                spec: format!("{}/{}", s.index, s.count),
                why: format!(
                    "the run was planned with {planned} {stage} shards (the array's size must equal \
                     the plan's --{stage}-shards)"
                ),
            }),
        }
    }

    /// Whether `path` already holds a complete shard of this run. A damaged or truncated file
    /// is redone; a file of another run is an error.
    fn complete(&self, path: &Path, provenance: &Provenance) -> Result<bool, BuildError> {
        match read_shard(path, provenance) {
            Ok(_) => Ok(true),
            Err(BuildError::ShardMissing { .. }) => Ok(false),
            Err(e @ BuildError::ShardFile { .. }) => {
                log::warn!("{e}: redoing it");
                Ok(false)
            }
            Err(e) => Err(e),
        }
    }

    /// Extracts the features of shard `shard` (all shards when `None`), skipping complete ones.
    pub fn extract(&self, shard: Option<ShardSpec>) -> Result<(), BuildError> {
        let count = self.manifest.extract_shards;
        for index in self.shards("extract", count, shard)? {
            self.extract_one(index)
                .map_err(|source| BuildError::InShard {
                    stage: "extract",
                    index,
                    count,
                    source: Box::new(source),
                })?;
        }
        Ok(())
    }

    fn extract_one(&self, index: u32) -> Result<(), BuildError> {
        let count = self.manifest.extract_shards;
        let (path, provenance, range) = self.features_provenance(index)?;
        if self.complete(&path, &provenance)? {
            log::info!(
                "extract shard {index}/{count}: {} is complete, skipped",
                path.display()
            );
            return Ok(());
        }
        log::info!(
            "extract shard {index}/{count}: references {}..{} of {}",
            range.start,
            range.end,
            self.references.images.len()
        );
        let progress = StageProgress::new(
            format!("extract shard {index}/{count}"),
            "images",
            range.len(),
            false,
        );
        let extraction = extract_stage(
            &self.config.extractor,
            &self.references,
            range,
            &self.pool,
            &progress,
            true,
        )?;
        write_shard(&path, &provenance, &encode_features(&extraction)?)?;
        log::info!("extract shard {index}/{count}: wrote {}", path.display());
        Ok(())
    }

    /// Every image's features from the extraction shards; with `wanted`, only those images
    /// (the others are left empty and shards holding none of them are not read). Returns the
    /// model identity and the summed extraction time too.
    pub fn load_features(&self, wanted: Option<&[bool]>) -> Result<Extraction, BuildError> {
        let n = self.references.images.len();
        let mut features = FeatureSet {
            dim: 0,
            global_dim: 0,
            images: vec![ImageFeatures::default(); n],
        };
        let mut identity: Option<String> = None;
        let mut seconds = 0.0;
        for index in 0..self.manifest.extract_shards {
            let (path, provenance, range) = self.features_provenance(index)?;
            if let Some(w) = wanted
                && !w.get(range.clone()).is_some_and(|w| w.iter().any(|&x| x))
            {
                continue;
            }
            let (payload, _) = read_shard(&path, &provenance)?;
            let shard = decode_features(&path, &payload)?;
            drop(payload);
            let bad = |problem: String| BuildError::ShardFile {
                path: path.clone(),
                problem,
            };
            if shard.features.images.len() != range.len() {
                return Err(bad(format!(
                    "holds {} images, its range {}..{} has {}",
                    shard.features.images.len(),
                    range.start,
                    range.end,
                    range.len()
                )));
            }
            match &identity {
                None => {
                    features.dim = shard.features.dim;
                    features.global_dim = shard.features.global_dim;
                    identity = Some(shard.model_identity.clone());
                }
                Some(first) => {
                    if *first != shard.model_identity
                        || features.dim != shard.features.dim
                        || features.global_dim != shard.features.global_dim
                    {
                        return Err(bad(format!(
                            "made by {} (D = {}, G = {}), the first shard by {first} (D = {}, G = {})",
                            shard.model_identity,
                            shard.features.dim,
                            shard.features.global_dim,
                            features.dim,
                            features.global_dim
                        )));
                    }
                }
            }
            seconds += shard.seconds;
            for (i, image) in range.zip(shard.features.images) {
                if wanted.is_none_or(|w| w.get(i).copied().unwrap_or(false)) {
                    features.images[i] = image;
                }
            }
        }
        Ok(Extraction {
            features,
            model_identity: identity.unwrap_or_default(),
            seconds,
        })
    }

    /// Selects the pairs from every extraction shard's features (skipped when complete).
    pub fn pairs(&self) -> Result<(), BuildError> {
        let (path, provenance) = self.pairs_provenance()?;
        if self.complete(&path, &provenance)? {
            log::info!("pairs: {} is complete, skipped", path.display());
            return Ok(());
        }
        let extraction = self.load_features(None)?;
        let views = self.references.views();
        let pairs = pairs_stage(&views, &extraction.features, &self.config.pairs);
        write_shard(&path, &provenance, &encode_pairs(&pairs)?)?;
        log::info!("pairs: wrote {}", path.display());
        Ok(())
    }

    /// The pair list and its hash (the input of every match shard).
    pub fn load_pairs(&self) -> Result<(Vec<ImagePair>, u64), BuildError> {
        let (path, provenance) = self.pairs_provenance()?;
        let (payload, hash) = read_shard(&path, &provenance)?;
        let pairs = decode_pairs(&path, &payload)?;
        let n = self.references.images.len();
        if let Some(p) = pairs.iter().find(|p| p.a >= p.b || p.b as usize >= n) {
            return Err(BuildError::ShardFile {
                path,
                problem: format!("pair ({}, {}) is not two images of the {n}", p.a, p.b),
            });
        }
        Ok((pairs, hash))
    }

    /// Matches shard `shard` of the pairs (all shards when `None`), skipping complete ones.
    pub fn match_pairs(&self, shard: Option<ShardSpec>) -> Result<(), BuildError> {
        let count = self.manifest.match_shards;
        let shards = self.shards("match", count, shard)?;
        let (pairs, pairs_xxh3) = self.load_pairs()?;
        for index in shards {
            self.match_one(index, &pairs, pairs_xxh3)
                .map_err(|source| BuildError::InShard {
                    stage: "match",
                    index,
                    count,
                    source: Box::new(source),
                })?;
        }
        Ok(())
    }

    fn match_one(
        &self,
        index: u32,
        pairs: &[ImagePair],
        pairs_xxh3: u64,
    ) -> Result<(), BuildError> {
        let count = self.manifest.match_shards;
        let (path, provenance) = self.matches_provenance(index, pairs_xxh3)?;
        if self.complete(&path, &provenance)? {
            log::info!(
                "match shard {index}/{count}: {} is complete, skipped",
                path.display()
            );
            return Ok(());
        }
        let range = shard_range(pairs.len(), index, count);
        let mine = &pairs[range.clone()];
        let mut wanted = vec![false; self.references.images.len()];
        for p in mine {
            wanted[p.a as usize] = true;
            wanted[p.b as usize] = true;
        }
        log::info!(
            "match shard {index}/{count}: pairs {}..{} of {}, over {} images",
            range.start,
            range.end,
            pairs.len(),
            wanted.iter().filter(|&&w| w).count()
        );
        let start = Instant::now();
        let extraction = self.load_features(Some(&wanted))?;
        let views = self.references.views();
        let bearings = bearings_stage(&views, &extraction.features, &self.pool);
        let progress = StageProgress::new(
            format!("match shard {index}/{count}"),
            "pairs",
            mine.len(),
            false,
        );
        let matched = match_stage(
            mine,
            &self.references,
            &views,
            &extraction.features,
            &bearings,
            &self.config.matching,
            &self.pool,
            &progress,
        )?;
        let seconds = start.elapsed().as_secs_f64();
        write_shard(&path, &provenance, &encode_matches(&matched, seconds)?)?;
        log::info!("match shard {index}/{count}: wrote {}", path.display());
        Ok(())
    }

    /// Every pair's matches from the match shards, in pair order, and the summed matching time.
    pub fn load_matches(&self) -> Result<(Vec<PairMatches>, f64), BuildError> {
        let (pairs, pairs_xxh3) = self.load_pairs()?;
        let count = self.manifest.match_shards;
        let mut all = Vec::with_capacity(pairs.len());
        let mut seconds = 0.0;
        for index in 0..count {
            let (path, provenance) = self.matches_provenance(index, pairs_xxh3)?;
            let (payload, _) = read_shard(&path, &provenance)?;
            let (matched, s) = decode_matches(&path, &payload)?;
            let range = shard_range(pairs.len(), index, count);
            if matched.len() != range.len()
                || matched
                    .iter()
                    .zip(&pairs[range.clone()])
                    .any(|(m, p)| m.pair != *p)
            {
                return Err(BuildError::ShardFile {
                    path,
                    problem: format!(
                        "does not hold the matches of pairs {}..{} of {}",
                        range.start,
                        range.end,
                        pairs.len()
                    ),
                });
            }
            seconds += s;
            all.extend(matched);
        }
        Ok((all, seconds))
    }

    /// The reduce: tracks, triangulation, the map at the plan's `out` and its report.
    pub fn reduce(&self) -> Result<BuildReport, BuildError> {
        let start = Instant::now();
        let (matched, matching) = self.load_matches()?;
        log::info!(
            "reduce: {} pairs, {} verified matches from {} match shard(s)",
            matched.len(),
            matched.iter().map(|m| m.verified.len()).sum::<usize>(),
            self.manifest.match_shards
        );
        let extraction = self.load_features(None)?;
        let seconds = StageSeconds {
            extraction: extraction.seconds,
            matching,
            ..StageSeconds::default()
        };
        reduce_stage(
            &self.config.reduce_settings(),
            &self.references,
            &extraction.features,
            &extraction.model_identity,
            &matched,
            seconds,
            &self.pool,
            start,
        )
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |name| {
            vars.iter()
                .find(|(k, _)| *k == name)
                .map(|(_, v)| (*v).to_owned())
        }
    }

    #[test]
    fn shard_spec_parses_index_over_count_and_refuses_out_of_range() {
        assert_eq!(
            "2/4".parse::<ShardSpec>().unwrap(),
            ShardSpec { index: 2, count: 4 }
        );
        for bad in ["4/4", "0/0", "1", "a/2", "-1/3"] {
            let e = bad.parse::<ShardSpec>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
    }

    #[test]
    fn slurm_array_position_counts_from_the_array_minimum_and_step() {
        let one_based = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ];
        assert_eq!(
            ShardSpec::from_slurm(env(&one_based)).unwrap(),
            Some(ShardSpec { index: 2, count: 4 })
        );
        let stepped = [
            ("SLURM_ARRAY_TASK_ID", "6"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ];
        assert_eq!(
            ShardSpec::from_slurm(env(&stepped)).unwrap(),
            Some(ShardSpec { index: 3, count: 4 })
        );
        assert_eq!(ShardSpec::from_slurm(env(&[])).unwrap(), None);
        let no_count = [("SLURM_ARRAY_TASK_ID", "0")];
        let e = ShardSpec::from_slurm(env(&no_count))
            .unwrap_err()
            .to_string();
        assert!(e.contains("SLURM_ARRAY_TASK_COUNT"), "{e}");
    }

    #[test]
    fn shard_ranges_cover_every_item_once_in_order() {
        for (len, count) in [(0, 3), (1, 4), (8, 3), (11, 4), (134_000, 100)] {
            let mut next = 0;
            for index in 0..count {
                let r = shard_range(len, index, count);
                assert_eq!(r.start, next);
                assert!(r.len() <= len / count as usize + 1);
                next = r.end;
            }
            assert_eq!(next, len);
        }
    }
}
