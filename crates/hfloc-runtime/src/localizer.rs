//! The coarse-to-fine localizer (HF-Net, Sarlin et al. 2019, section 3):
//! features → PCA-reduced global retrieval of prior frames → covisibility clustering into
//! places → per place, landmark-aware 2D-3D matching → P3P-RANSAC + refinement, stopping at
//! the first place that yields a pose with enough inliers. That pose then seeds a second
//! matching of the place by projection, and the pose is estimated again on those matches.
//!
//! Every buffer is sized in [`Localizer::new`] from the map and the
//! keypoint cap, so [`Localizer::localize`] allocates nothing of its own.

use std::time::Instant;

use hfloc_core::camera::Camera;
use hfloc_core::covis::{CovisClusterer, Place};
use hfloc_core::matching::{
    DEFAULT_TILE_ROWS, DbDescriptors, LandmarkMatcher, MatchBuffer, ProjectionMatcher,
    ProjectionSearch, RowBlock, RowBlocks,
};
use hfloc_core::pose::Pose;
use hfloc_core::ransac::{PnpEstimate, PnpRansac, PnpRansacConfig};
use hfloc_core::retrieval::{MAX_PRIORS, Pca, Prior, top_k};
use hfloc_map::map::{DescriptorRows, MapView, NO_STAND_IN, ObservationsView};
use hfloc_net::{FeatureExtractor, Features, NetError};

/// Parameters of the localizer; the defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizerConfig {
    /// Prior frames retrieved by the global descriptor.
    pub num_priors: usize,
    /// Landmark-aware ratio test threshold.
    pub ratio: f32,
    /// P3P-RANSAC settings: 12 px threshold and 12 inliers by default.
    pub ransac: PnpRansacConfig,
    /// Places tried before giving up (at most `num_priors`).
    pub max_places: usize,
    /// When the previous frame localized, try its place first and skip retrieval.
    pub temporal_prior: bool,
    /// Once a place gives a pose, match its points again by projection from that pose and
    /// re-estimate ([`hfloc_core::matching::ProjectionMatcher`]); `None` keeps the first pose.
    pub projection_search: Option<ProjectionSearch>,
    /// Threads that search a place's rows, 1 or 2: with 2, a second thread searches half of
    /// each frame's keypoints ([`LandmarkMatcher::with_helper_thread`]), on the core that
    /// inference on one thread leaves idle while the frame matches; the matches are the same.
    /// A machine with one core searches on the calling thread either way.
    pub matching_threads: usize,
}

/// Default [`LocalizerConfig::projection_search`]: 6 px around each projected point, the
/// paper's ratio, and no lone candidate farther than 0.8 (a cosine of 0.68). Chosen on the
/// shared scenes (models/MODEL.md, "The second matching, by projection"): every radius from
/// 4 to 8 px lowered the Strecha errors, and 6 px was the one that lost no query at any
/// threshold.
pub const DEFAULT_PROJECTION_SEARCH: ProjectionSearch = ProjectionSearch {
    radius_px: 6.0,
    ratio: 0.9,
    max_distance: 0.8,
};

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self {
            num_priors: 10,
            ratio: 0.9,
            ransac: PnpRansacConfig {
                reprojection_threshold_px: 12.0,
                min_inliers: 12,
                ..PnpRansacConfig::default()
            },
            max_places: MAX_PRIORS,
            temporal_prior: false,
            projection_search: Some(DEFAULT_PROJECTION_SEARCH),
            matching_threads: 2,
        }
    }
}

/// Errors of the localizer: configuration and model/map mismatches at start-up, inference
/// failures per frame.
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error("map and model do not fit together: {0}")]
    Mismatch(String),
    #[error("invalid localizer configuration: {0}")]
    Config(String),
    #[error("{stage}: {message}")]
    Stage {
        stage: &'static str,
        message: String,
    },
}

fn stage(stage: &'static str) -> impl Fn(String) -> LocalizeError {
    move |message| LocalizeError::Stage { stage, message }
}

/// How a localization ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LocalizeStatus {
    /// A place gave a pose with at least `min_inliers` inliers.
    Localized,
    /// No place succeeded; the pose is the best prior frame's (a coarse estimate).
    CoarseOnly,
    /// The map retrieved nothing (no references or no global descriptor).
    Failed,
}

impl LocalizeStatus {
    pub fn name(self) -> &'static str {
        match self {
            Self::Localized => "localized",
            Self::CoarseOnly => "coarse",
            Self::Failed => "failed",
        }
    }
}

/// Wall time per stage, in milliseconds, as in the paper's timing table.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    /// Feature extraction, the global descriptor's network included when retrieval ran.
    pub features_ms: f64,
    /// Retrieval: PCA and the nearest references.
    pub global_ms: f64,
    pub covis_ms: f64,
    pub matching_ms: f64,
    pub pnp_ms: f64,
}

impl StageTimings {
    pub fn total_ms(&self) -> f64 {
        self.features_ms + self.global_ms + self.covis_ms + self.matching_ms + self.pnp_ms
    }
}

/// The result of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Localization {
    pub status: LocalizeStatus,
    /// World-to-camera pose (the best prior's when `status` is `CoarseOnly`).
    pub pose: Pose,
    pub inliers: usize,
    /// 2D-3D matches in the chosen (or last tried) place: the second matching's, by
    /// projection, when its pose was kept.
    pub matches: usize,
    /// Index of the chosen place in retrieval order (0 = best), or of the last one tried.
    /// When the temporal prior's place gave the pose (`used_temporal_prior`), the index that
    /// place had in the retrieval of the frame it was first found in.
    pub place: usize,
    /// Places matched, the temporal prior's included.
    pub places_tried: usize,
    /// Map image index of the best prior frame, if any.
    pub best_prior: Option<u32>,
    /// Map image with the most inlier observations in the chosen place (for figures).
    pub best_reference: Option<u32>,
    pub keypoints: usize,
    /// The temporal prior's place was tried first (retrieval ran only if it failed).
    pub tried_temporal_prior: bool,
    /// The temporal prior's place gave the pose; retrieval was skipped.
    pub used_temporal_prior: bool,
    /// The deadline passed with places left untried, and they were not tried.
    pub deadline_hit: bool,
    /// Some capacity was exceeded and input was dropped deterministically.
    pub truncated: bool,
    pub timings: StageTimings,
}

/// One 2D-3D correspondence of the last localization, for figures and evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub keypoint: [f32; 2],
    pub point: u32,
    /// Map observation row the keypoint matched.
    pub observation: u32,
    pub inlier: bool,
}

/// The localizer: a feature extractor, a map view and every workspace the hot path needs.
pub struct Localizer<'m> {
    map: MapView<'m>,
    config: LocalizerConfig,
    extractor: FeatureExtractor,
    features: Features,
    reduced: Vec<f32>,
    priors: heapless::Vec<Prior, MAX_PRIORS>,
    places: heapless::Vec<Place, MAX_PRIORS>,
    clusterer: CovisClusterer,
    matcher: LandmarkMatcher,
    /// Matches of the current place; `db_row` is the map's observation row (the matcher
    /// reads each reference image's observations in place, as a row block).
    matches: MatchBuffer,
    projection_matcher: ProjectionMatcher,
    /// Matches by projection, swapped into `matches` when their pose is kept.
    projected: MatchBuffer,
    keypoints_2d: Vec<[f32; 2]>,
    points_3d: Vec<[f32; 3]>,
    ransac: PnpRansac,
    /// Place of the last successful frame, for the temporal prior.
    last_place: Option<Place>,
    /// That place's index in the retrieval it came from, reported again on a prior hit.
    last_place_index: usize,
    /// Per reference image, inlier observations in the chosen place (reset per frame).
    reference_votes: Vec<u32>,
    last_correspondences: usize,
}

impl std::fmt::Debug for Localizer<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Localizer")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl<'m> Localizer<'m> {
    /// Checks that `extractor` fits `map` and sizes every workspace.
    pub fn new(
        map: MapView<'m>,
        extractor: FeatureExtractor,
        config: LocalizerConfig,
    ) -> Result<Self, LocalizeError> {
        if config.num_priors == 0 || config.num_priors > MAX_PRIORS {
            return Err(LocalizeError::Config(format!(
                "num_priors {} must be in 1..={MAX_PRIORS}",
                config.num_priors
            )));
        }
        if !(config.ratio > 0.0 && config.ratio <= 1.0) {
            return Err(LocalizeError::Config(format!(
                "ratio {} must be in (0, 1]",
                config.ratio
            )));
        }
        if let Some(search) = config.projection_search {
            let valid = search.radius_px.is_finite()
                && search.radius_px > 0.0
                && search.ratio > 0.0
                && search.ratio <= 1.0
                && search.max_distance.is_finite()
                && search.max_distance >= 0.0;
            if !valid {
                return Err(LocalizeError::Config(format!(
                    "projection search {search:?}: the radius must be positive, the ratio in (0, 1] and the distance limit finite and not negative"
                )));
            }
        }
        let dim = extractor.dim();
        if dim != map.local_desc_dim() {
            return Err(LocalizeError::Mismatch(format!(
                "model local descriptors have {dim} dimensions, the map's have {}",
                map.local_desc_dim()
            )));
        }
        let global_dim = extractor.global_dim();
        if global_dim == 0 {
            return Err(LocalizeError::Mismatch(
                "the model set has no global descriptor for retrieval".into(),
            ));
        }
        if global_dim != map.pca_mean().len() {
            return Err(LocalizeError::Mismatch(format!(
                "model global descriptor has {global_dim} dimensions, the map's PCA expects {}",
                map.pca_mean().len()
            )));
        }
        let layout = extractor.local_layout();
        let params = map.params();
        if (layout.width, layout.height)
            != (
                params.input_width() as usize,
                params.input_height() as usize,
            )
        {
            return Err(LocalizeError::Mismatch(format!(
                "model runs at {}x{}, the map was built at {}x{}",
                layout.width,
                layout.height,
                params.input_width(),
                params.input_height()
            )));
        }
        let max_keypoints = extractor.max_keypoints();
        let ransac = PnpRansac::new(max_keypoints, config.ransac)
            .map_err(|e| LocalizeError::Config(e.to_string()))?;
        let mut matcher = LandmarkMatcher::new(max_keypoints, dim, DEFAULT_TILE_ROWS)
            .map_err(|e| LocalizeError::Config(e.to_string()))?;
        match config.matching_threads {
            1 => {}
            2 if std::thread::available_parallelism().map_or(1, usize::from) >= 2 => {
                matcher = matcher
                    .with_helper_thread()
                    .map_err(|e| LocalizeError::Config(e.to_string()))?;
            }
            2 => log::debug!("one core: matching stays on the calling thread"),
            n => {
                return Err(LocalizeError::Config(format!(
                    "matching_threads must be 1 or 2, not {n}"
                )));
            }
        }
        let projection_matcher = ProjectionMatcher::new(max_keypoints, dim)
            .map_err(|e| LocalizeError::Config(e.to_string()))?;
        Ok(Self {
            features: extractor.new_features(),
            reduced: vec![0.0; map.reduced_global_dim()],
            priors: heapless::Vec::new(),
            places: heapless::Vec::new(),
            clusterer: CovisClusterer::new(map.n_images(), map.n_points()),
            matcher,
            matches: MatchBuffer::with_capacity(max_keypoints),
            projection_matcher,
            projected: MatchBuffer::with_capacity(max_keypoints),
            keypoints_2d: Vec::with_capacity(max_keypoints),
            points_3d: Vec::with_capacity(max_keypoints),
            ransac,
            last_place: None,
            last_place_index: 0,
            reference_votes: vec![0; map.n_images()],
            last_correspondences: 0,
            map,
            config,
            extractor,
        })
    }

    pub fn config(&self) -> &LocalizerConfig {
        &self.config
    }

    pub fn map(&self) -> &MapView<'m> {
        &self.map
    }

    /// The features of the last frame.
    pub fn features(&self) -> &Features {
        &self.features
    }

    /// Forgets the temporal prior (e.g. after a camera restart).
    pub fn reset_temporal_prior(&mut self) {
        self.last_place = None;
    }

    /// Localizes one 8-bit grayscale frame (`stride` bytes per row) seen by `camera`, trying
    /// every retrieved place (up to `max_places`) until one gives a pose.
    pub fn localize(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        camera: &Camera,
    ) -> Result<Localization, LocalizeError> {
        self.localize_within(pixels, width, height, stride, camera, None)
    }

    /// [`Self::localize`] within a frame budget: once `deadline` has passed, no further place
    /// is tried (the first always is) and the result says so (`deadline_hit`). `None` is
    /// [`Self::localize`].
    pub fn localize_within(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        camera: &Camera,
        deadline: Option<Instant>,
    ) -> Result<Localization, LocalizeError> {
        if (camera.width as usize, camera.height as usize) != (width, height) {
            return Err(LocalizeError::Mismatch(format!(
                "camera is {}x{} but the frame is {width}x{height}",
                camera.width, camera.height
            )));
        }
        let mut timings = StageTimings::default();
        let t = Instant::now();
        // The global descriptor waits until retrieval needs it: a frame the temporal prior's
        // place localizes never computes it.
        self.extractor
            .extract_local(pixels, width, height, stride, &mut self.features)?;
        timings.features_ms = ms(t);

        let mut result = Localization {
            status: LocalizeStatus::Failed,
            pose: Pose::identity(),
            inliers: 0,
            matches: 0,
            place: 0,
            places_tried: 0,
            best_prior: None,
            best_reference: None,
            keypoints: self.features.len(),
            tried_temporal_prior: false,
            used_temporal_prior: false,
            deadline_hit: false,
            truncated: false,
            timings,
        };
        let past_deadline = || deadline.is_some_and(|deadline| Instant::now() >= deadline);

        if self.config.temporal_prior
            && let Some(place) = self.last_place.take()
        {
            result.tried_temporal_prior = true;
            result.places_tried = 1;
            result.place = self.last_place_index;
            if self.try_place(&place, camera, &mut result)? {
                result.status = LocalizeStatus::Localized;
                result.used_temporal_prior = true;
                self.last_place = Some(place);
                return Ok(result);
            }
        }

        let t = Instant::now();
        self.extractor.extract_global(&mut self.features)?;
        result.timings.features_ms += ms(t);
        let t = Instant::now();
        self.retrieve()?;
        result.timings.global_ms = ms(t);
        result.best_prior = self.priors.first().map(|p| p.image);

        let t = Instant::now();
        let map = self.map;
        self.clusterer
            .cluster(
                &self.priors,
                |i| map.image_points(i as usize).unwrap_or(&[]),
                |p| map.point_images(p as usize).unwrap_or(&[]),
                &mut self.places,
            )
            .map_err(|e| stage("covisibility")(e.to_string()))?;
        result.timings.covis_ms = ms(t);

        for index in 0..self.places.len().min(self.config.max_places) {
            if result.places_tried > 0 && past_deadline() {
                result.deadline_hit = true;
                break;
            }
            let place = self.places[index].clone();
            result.place = index;
            result.places_tried += 1;
            if self.try_place(&place, camera, &mut result)? {
                result.status = LocalizeStatus::Localized;
                self.last_place = Some(place);
                self.last_place_index = index;
                return Ok(result);
            }
        }
        self.last_place = None;
        if let Some(best) = result.best_prior {
            let image = self
                .map
                .image(best as usize)
                .ok_or_else(|| stage("coarse pose")(format!("no image {best}")))?;
            result.pose = Pose::from_colmap(image.qvec(), image.tvec())
                .map_err(|e| stage("coarse pose")(e.to_string()))?;
            result.status = LocalizeStatus::CoarseOnly;
        }
        Ok(result)
    }

    /// The 2D-3D correspondences of the last place tried, with RANSAC's inlier flags.
    pub fn correspondences(&self) -> impl Iterator<Item = Correspondence> + '_ {
        let inliers = self.ransac.inliers();
        self.matches
            .as_slice()
            .iter()
            .take(self.last_correspondences)
            .enumerate()
            .map(move |(i, m)| Correspondence {
                keypoint: self.features.keypoints[m.query as usize],
                point: m.point,
                observation: m.db_row,
                inlier: inliers.get(i).copied().unwrap_or(false),
            })
    }

    /// PCA-projects the query's global descriptor and keeps the top `num_priors` references.
    fn retrieve(&mut self) -> Result<(), LocalizeError> {
        let pca = Pca::new(self.map.pca_mean(), self.map.pca_basis())
            .map_err(|e| stage("global")(e.to_string()))?;
        pca.project(&self.features.global, &mut self.reduced)
            .map_err(|e| stage("global")(e.to_string()))?;
        top_k(
            &self.reduced,
            DbDescriptors::F16(self.map.global_descriptors()),
            self.config.num_priors,
            &mut self.priors,
        )
        .map_err(|e| stage("global")(e.to_string()))
    }

    /// Matches the frame against one place and runs PnP; true when the pose is accepted.
    fn try_place(
        &mut self,
        place: &Place,
        camera: &Camera,
        result: &mut Localization,
    ) -> Result<bool, LocalizeError> {
        let t = Instant::now();
        let (blocks, truncated) = self.gather_place(place);
        result.truncated |= truncated;
        self.matches.clear();
        let stats = self
            .matcher
            .match_row_blocks(
                &self.features.descriptors,
                &blocks,
                self.config.ratio,
                &mut self.matches,
            )
            .map_err(|e| stage("matching")(e.to_string()))?;
        result.truncated |= stats.truncated > 0;
        result.matches = self.matches.len();
        result.timings.matching_ms += ms(t);

        let Some(estimate) = self.estimate_pose(camera, false, result) else {
            return Ok(false);
        };
        let accepted = estimate.num_inliers >= self.config.ransac.min_inliers;
        if accepted && let Some(search) = self.config.projection_search {
            self.rematch_by_projection(&blocks, camera, &search, &estimate, result)?;
        }
        result.best_reference = self.vote_best_reference();
        Ok(accepted)
    }

    /// P3P-RANSAC on `self.matches` (or on `self.projected` when `projected`), recording
    /// the pose and inliers in `result`.
    fn estimate_pose(
        &mut self,
        camera: &Camera,
        projected: bool,
        result: &mut Localization,
    ) -> Option<PnpEstimate> {
        let t = Instant::now();
        let matches = if projected {
            &self.projected
        } else {
            &self.matches
        };
        self.keypoints_2d.clear();
        self.points_3d.clear();
        let xyz = self.map.points_xyz();
        for m in matches.as_slice() {
            self.keypoints_2d
                .push(self.features.keypoints[m.query as usize]);
            self.points_3d.push(xyz[m.point as usize]);
        }
        self.last_correspondences = matches.len();
        let estimate = self
            .ransac
            .estimate(camera, &self.keypoints_2d, &self.points_3d);
        result.timings.pnp_ms += ms(t);
        let estimate = estimate.ok()?;
        result.truncated |= estimate.truncated;
        result.inliers = estimate.num_inliers;
        result.pose = estimate.pose;
        Some(estimate)
    }

    /// Matches the place's points again by projection from `first`'s pose and estimates
    /// the pose on those matches. It is kept when it has at least `first`'s inliers;
    /// otherwise `first` is estimated again from the first matches (RANSAC reseeds on every
    /// call, so it is the same pose) and the pose, inliers and matches are the first ones.
    fn rematch_by_projection(
        &mut self,
        blocks: &RowBlocks<'m>,
        camera: &Camera,
        search: &ProjectionSearch,
        first: &PnpEstimate,
        result: &mut Localization,
    ) -> Result<(), LocalizeError> {
        let t = Instant::now();
        self.projected.clear();
        let stats = self
            .projection_matcher
            .match_by_projection(
                camera,
                &first.pose,
                &self.features.keypoints,
                &self.features.descriptors,
                blocks,
                self.map.points_xyz(),
                search,
                &mut self.projected,
            )
            .map_err(|e| stage("matching")(e.to_string()))?;
        result.truncated |= stats.truncated > 0;
        result.timings.matching_ms += ms(t);
        match self.estimate_pose(camera, true, result) {
            Some(second) if second.num_inliers >= first.num_inliers => {
                std::mem::swap(&mut self.matches, &mut self.projected);
                result.matches = self.matches.len();
            }
            _ => {
                self.estimate_pose(camera, false, result);
            }
        }
        Ok(())
    }

    /// The place's observations as row blocks read in place from the map (no copy): of each
    /// reference image, the rows without a stand-in and those whose stand-in image is not in
    /// the place; a row whose stand-in is in the place is a near-duplicate of a row searched
    /// there. The map keeps each image's rows grouped by stand-in, so these are a few runs;
    /// adjacent ones are merged. Runs beyond the block capacity are dropped, in place order
    /// (deterministic), and reported.
    fn gather_place(&self, place: &Place) -> (RowBlocks<'m>, bool) {
        let mut blocks = RowBlocks::new();
        for &frame in &place.frames {
            let Some(obs) = self.map.image_observations(frame as usize) else {
                continue;
            };
            for rows in searched_rows(obs.stand_ins, obs.len(), &place.frames) {
                if blocks.push(row_block(&obs, rows)).is_err() {
                    return (blocks, true);
                }
            }
        }
        (blocks, false)
    }

    /// The reference image whose observations gave the most inliers.
    fn vote_best_reference(&mut self) -> Option<u32> {
        let inliers = self.ransac.inliers();
        let mut best: Option<(u32, u32)> = None;
        let mut touched = 0usize;
        for (m, inlier) in self.matches.as_slice().iter().zip(inliers) {
            if !inlier {
                continue;
            }
            let Some(image) = self.image_of_row(m.db_row) else {
                continue;
            };
            let votes = &mut self.reference_votes[image as usize];
            *votes += 1;
            touched += 1;
            if best.is_none_or(|(_, v)| *votes > v) {
                best = Some((image, *votes));
            }
        }
        if touched > 0 {
            self.reference_votes.fill(0);
        }
        best.map(|(image, _)| image)
    }

    /// Map image owning observation `row` (images hold contiguous, ordered runs).
    fn image_of_row(&self, row: u32) -> Option<u32> {
        let images = self.map.images();
        let index = images.partition_point(|image| image.obs_range().end <= row as usize);
        (index < images.len()).then_some(index as u32)
    }
}

/// The rows of one image that a place searches, as merged contiguous ranges: those without a
/// stand-in and those whose stand-in image is not among `place_frames`. `stand_ins` holds
/// the image's rows' stand-ins in the map's order (grouped by stand-in), or is empty when
/// the map has none (then all `len` rows, one range).
fn searched_rows<'a>(
    stand_ins: &'a [u32],
    len: usize,
    place_frames: &'a [u32],
) -> impl Iterator<Item = std::ops::Range<usize>> + 'a {
    let searched = |s: u32| s == NO_STAND_IN || !place_frames.contains(&s);
    let mut next = 0;
    std::iter::from_fn(move || {
        // Skip the rows whose stand-in is in the place, then take every searched row after.
        while next < len && !stand_ins.get(next).is_none_or(|&s| searched(s)) {
            next += 1;
        }
        if next >= len {
            return None;
        }
        let start = next;
        while next < len && stand_ins.get(next).is_none_or(|&s| searched(s)) {
            next += 1;
        }
        Some(start..next)
    })
}

/// Rows `rows` of an image's observations as one block, in place.
fn row_block<'m>(obs: &ObservationsView<'m>, rows: std::ops::Range<usize>) -> RowBlock<'m> {
    let values = rows.start * obs.dim..rows.end * obs.dim;
    let descriptors = match obs.desc {
        DescriptorRows::F16(d) => DbDescriptors::F16(&d[values]),
        DescriptorRows::I8 { data, scale } => DbDescriptors::I8 {
            data: &data[values],
            scale,
        },
    };
    RowBlock {
        first_row: obs.first + rows.start as u32,
        points: &obs.points[rows],
        descriptors,
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(stand_ins: &[u32], len: usize, place: &[u32]) -> Vec<std::ops::Range<usize>> {
        searched_rows(stand_ins, len, place).collect()
    }

    #[test]
    fn a_map_without_stand_ins_searches_every_row_in_one_range() {
        assert_eq!(rows(&[], 5, &[0, 1]), vec![0..5]);
        assert!(rows(&[], 0, &[0]).is_empty());
    }

    #[test]
    fn rows_whose_stand_in_is_in_the_place_are_skipped_and_the_rest_merged() {
        let m = NO_STAND_IN;
        // Image 4's rows: two of its own, then stand-ins 1, 1, 2, 3.
        let stand_ins = [m, m, 1, 1, 2, 3];
        assert_eq!(rows(&stand_ins, 6, &[4, 1, 2, 3]), vec![0..2]);
        assert_eq!(rows(&stand_ins, 6, &[4, 2]), vec![0..4, 5..6]);
        assert_eq!(rows(&stand_ins, 6, &[4]), vec![0..6]);
        assert_eq!(rows(&[1, 1, 3], 3, &[1, 0]), vec![2..3]);
        assert!(rows(&[1, 1], 2, &[1]).is_empty());
    }
}
