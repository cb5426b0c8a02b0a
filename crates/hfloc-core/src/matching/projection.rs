//! Matching by projection: once a place has given a pose, each of its 3D points is projected
//! into the frame and matched only against the keypoints within a few pixels of where it
//! lands (ORB-SLAM's "search by projection", Mur-Artal et al. 2015).
//!
//! Why: the first matching ranks every row of the place for every keypoint, so a true match
//! whose descriptor has a near twin anywhere in the place fails the ratio test. The pose
//! removes nearly all of those rivals, and the correspondences it recovers, spread over the
//! frame, pin the refined pose down more tightly than the first set did.
//!
//! [`ProjectionMatcher`] is sized once; [`ProjectionMatcher::match_by_projection`] never
//! allocates. Keypoints are bucketed in a fixed grid (at most [`GRID_COLUMNS`] x
//! [`GRID_ROWS`] cells, each at least the search radius wide), so one projected point looks
//! at the keypoints of a 3x3 block of cells at most.

use nalgebra::{Point2, Vector3};

use super::{
    Match, MatchError, MatchSink, MatchStats, RowBlock, check_ratio, rows_of, squared_distance,
};
use crate::camera::Camera;
use crate::pose::Pose;

/// Most grid columns: with a 6-px radius a 1024-px frame gets 16-px cells, a 640-px one 10-px.
pub const GRID_COLUMNS: usize = 64;
/// Most grid rows.
pub const GRID_ROWS: usize = 48;
const GRID_CELLS: usize = GRID_COLUMNS * GRID_ROWS;
/// Marks a keypoint with no candidate yet.
const NO_POINT: u32 = u32::MAX;

/// Parameters of the search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectionSearch {
    /// A keypoint is a candidate for a point projected within this distance (pixels).
    pub radius_px: f32,
    /// Landmark-aware ratio test among a keypoint's candidates, as in the first matching.
    pub ratio: f32,
    /// Largest L2 distance between unit descriptors that is accepted: a lone candidate has
    /// no rival to be tested against, so it must look like the keypoint in itself.
    pub max_distance: f32,
}

/// Best and second-best candidate rows of one keypoint.
#[derive(Debug, Clone, Copy)]
struct Candidates {
    best_dot: f32,
    best_point: u32,
    best_row: u32,
    second_dot: f32,
    second_point: u32,
}

impl Candidates {
    const EMPTY: Candidates = Candidates {
        best_dot: f32::NEG_INFINITY,
        best_point: NO_POINT,
        best_row: 0,
        second_dot: f32::NEG_INFINITY,
        second_point: NO_POINT,
    };

    fn offer(&mut self, dot: f32, point: u32, row: u32) {
        if dot > self.best_dot {
            self.second_dot = self.best_dot;
            self.second_point = self.best_point;
            self.best_dot = dot;
            self.best_point = point;
            self.best_row = row;
        } else if dot > self.second_dot {
            self.second_dot = dot;
            self.second_point = point;
        }
    }

    /// Keypoint `query`'s match, if its nearest candidate passes `search`'s tests.
    fn accepted(&self, query: u32, search: &ProjectionSearch) -> Option<Match> {
        if self.best_point == NO_POINT {
            return None;
        }
        let d1_sq = squared_distance(self.best_dot);
        let rival = self.second_point != NO_POINT && self.second_point != self.best_point;
        let ambiguous =
            rival && d1_sq >= search.ratio * search.ratio * squared_distance(self.second_dot);
        (d1_sq <= search.max_distance * search.max_distance && !ambiguous).then(|| Match {
            query,
            point: self.best_point,
            db_row: self.best_row,
            distance: d1_sq.sqrt(),
        })
    }
}

/// Cell geometry of one frame's grid.
#[derive(Debug, Clone, Copy)]
struct Grid {
    cell: f32,
    columns: usize,
    rows: usize,
}

impl Grid {
    fn new(width: f32, height: f32, radius: f32) -> Self {
        let cell = radius
            .max(width / GRID_COLUMNS as f32)
            .max(height / GRID_ROWS as f32)
            .max(1.0);
        let count = |extent: f32, most: usize| ((extent / cell).ceil() as usize).clamp(1, most);
        Self {
            cell,
            columns: count(width, GRID_COLUMNS),
            rows: count(height, GRID_ROWS),
        }
    }

    /// Column (or row) of a coordinate, clamped into the grid.
    fn index(&self, v: f32, count: usize) -> usize {
        if v.is_nan() || v <= 0.0 {
            return 0;
        }
        ((v / self.cell) as usize).min(count - 1)
    }

    fn cell_of(&self, x: f32, y: f32) -> usize {
        self.index(y, self.rows) * self.columns + self.index(x, self.columns)
    }
}

/// Workspace of the search, sized for `max_keypoints` keypoints of `dim` values.
#[derive(Debug, Clone)]
pub struct ProjectionMatcher {
    dim: usize,
    /// Start of each cell's keypoints in `bucketed` (counting sort), plus the end.
    cell_start: Vec<u32>,
    bucketed: Vec<u32>,
    candidates: Vec<Candidates>,
}

impl ProjectionMatcher {
    pub fn new(max_keypoints: usize, dim: usize) -> Result<Self, MatchError> {
        if dim == 0 {
            return Err(MatchError::ZeroDimension);
        }
        Ok(Self {
            dim,
            cell_start: vec![0; GRID_CELLS + 1],
            bucketed: vec![0; max_keypoints],
            candidates: vec![Candidates::EMPTY; max_keypoints],
        })
    }

    /// Most keypoints one call accepts.
    pub fn max_keypoints(&self) -> usize {
        self.candidates.len()
    }

    /// Matches `keypoints` (pixels, COLMAP convention; `descriptors` is `n × dim`,
    /// L2-normalised) to the points of `blocks` seen from `pose` through `camera`; the
    /// world coordinates of point `p` are `points_xyz[p]`. Appends at most one [`Match`]
    /// per keypoint to `out`, in ascending keypoint order.
    ///
    /// Per keypoint, the candidates are the rows whose point projects within
    /// `search.radius_px`, ranked by descriptor distance; the nearest is accepted when it is
    /// within `search.max_distance` and, where a second candidate of another point exists,
    /// passes the ratio test (`d1 < ratio · d2`, as [`super::LandmarkMatcher`] does). Rows
    /// of points missing from `points_xyz`, behind the camera or outside the frame are
    /// skipped. Ties go to the row seen first.
    #[allow(clippy::too_many_arguments)]
    pub fn match_by_projection<S: MatchSink + ?Sized>(
        &mut self,
        camera: &Camera,
        pose: &Pose,
        keypoints: &[[f32; 2]],
        descriptors: &[f32],
        blocks: &[RowBlock<'_>],
        points_xyz: &[[f32; 3]],
        search: &ProjectionSearch,
        out: &mut S,
    ) -> Result<MatchStats, MatchError> {
        check_ratio(search.ratio)?;
        if !(search.radius_px.is_finite() && search.radius_px > 0.0) {
            return Err(MatchError::InvalidRadius(search.radius_px));
        }
        let dim = self.dim;
        let descriptor_rows = rows_of(descriptors.len(), dim, "keypoint descriptors")?;
        if descriptor_rows != keypoints.len() {
            return Err(MatchError::KeypointCountMismatch {
                keypoints: keypoints.len(),
                descriptors: descriptor_rows,
            });
        }
        for block in blocks {
            let rows = block.descriptors.rows(dim)?;
            if block.points.len() != rows {
                return Err(MatchError::PointCountMismatch {
                    got: block.points.len(),
                    expected: rows,
                });
            }
        }
        let n = keypoints.len();
        if n > self.candidates.len() {
            return Err(MatchError::TooManyQueries {
                queries: n,
                capacity: self.candidates.len(),
            });
        }
        let (width, height) = (camera.width as f32, camera.height as f32);
        let grid = Grid::new(width, height, search.radius_px);
        self.bucket(&grid, keypoints);
        self.candidates[..n].fill(Candidates::EMPTY);

        let radius = search.radius_px;
        let radius_sq = radius * radius;
        for block in blocks {
            for (offset, &point) in block.points.iter().enumerate() {
                let Some(xyz) = points_xyz.get(point as usize) else {
                    continue;
                };
                let world = Vector3::new(f64::from(xyz[0]), f64::from(xyz[1]), f64::from(xyz[2]));
                let Some(pixel) = camera.project(&pose.transform_vector(&world)) else {
                    continue;
                };
                let projected = Point2::new(pixel.x as f32, pixel.y as f32);
                if !(projected.x > -radius
                    && projected.y > -radius
                    && projected.x < width + radius
                    && projected.y < height + radius)
                {
                    continue;
                }
                let x0 = grid.index(projected.x - radius, grid.columns);
                let x1 = grid.index(projected.x + radius, grid.columns);
                let y0 = grid.index(projected.y - radius, grid.rows);
                let y1 = grid.index(projected.y + radius, grid.rows);
                let row = block.first_row + offset as u32;
                for cy in y0..=y1 {
                    let first = cy * grid.columns;
                    let span = self.cell_start[first + x0] as usize
                        ..self.cell_start[first + x1 + 1] as usize;
                    for &keypoint in &self.bucketed[span] {
                        let k = keypoint as usize;
                        let [kx, ky] = keypoints[k];
                        let (dx, dy) = (kx - projected.x, ky - projected.y);
                        if dx * dx + dy * dy > radius_sq {
                            continue;
                        }
                        let dot = block.descriptors.row_dot(
                            &descriptors[k * dim..(k + 1) * dim],
                            offset,
                            dim,
                        );
                        self.candidates[k].offer(dot, point, row);
                    }
                }
            }
        }

        let mut stats = MatchStats {
            queries: n,
            ..MatchStats::default()
        };
        for (k, found) in self.candidates[..n].iter().enumerate() {
            match found.accepted(k as u32, search) {
                None => stats.rejected_by_ratio += 1,
                Some(m) if out.try_push(m) => stats.matched += 1,
                Some(_) => stats.truncated += 1,
            }
        }
        Ok(stats)
    }

    /// Counting sort of the keypoints by cell, so each cell's keypoints are contiguous and
    /// in ascending order.
    fn bucket(&mut self, grid: &Grid, keypoints: &[[f32; 2]]) {
        let cells = grid.columns * grid.rows;
        let starts = &mut self.cell_start[..=cells];
        starts.fill(0);
        for &[x, y] in keypoints {
            starts[grid.cell_of(x, y) + 1] += 1;
        }
        for c in 0..cells {
            starts[c + 1] += starts[c];
        }
        // Fill from each cell's start, then restore the starts by shifting back.
        for (k, &[x, y]) in keypoints.iter().enumerate() {
            let cell = grid.cell_of(x, y);
            self.bucketed[starts[cell] as usize] = k as u32;
            starts[cell] += 1;
        }
        for c in (1..=cells).rev() {
            starts[c] = starts[c - 1];
        }
        starts[0] = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{TestRng, allocations_during, random_unit_rows};
    use super::super::{DbDescriptors, MatchBuffer};
    use super::*;

    const DIM: usize = 8;
    const SEARCH: ProjectionSearch = ProjectionSearch {
        radius_px: 8.0,
        ratio: 0.9,
        max_distance: 1.0,
    };

    fn camera() -> Camera {
        Camera::from_colmap("PINHOLE", 640, 480, &[500.0, 500.0, 320.0, 240.0]).unwrap()
    }

    /// The world point that the identity pose projects to `pixel`, at depth `z`.
    fn point_at(pixel: [f32; 2], z: f32) -> [f32; 3] {
        [
            (pixel[0] - 320.0) / 500.0 * z,
            (pixel[1] - 240.0) / 500.0 * z,
            z,
        ]
    }

    fn unit(axis: usize, lean: f32) -> Vec<f32> {
        let mut v = vec![0.0; DIM];
        v[axis] = 1.0;
        v[(axis + 1) % DIM] = lean;
        let norm = (1.0 + lean * lean).sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
        v
    }

    fn run(
        keypoints: &[[f32; 2]],
        descriptors: &[f32],
        rows: &[f32],
        row_points: &[u32],
        xyz: &[[f32; 3]],
        search: &ProjectionSearch,
    ) -> Vec<Match> {
        let blocks = [RowBlock {
            first_row: 100,
            points: row_points,
            descriptors: DbDescriptors::F32(rows),
        }];
        let mut matcher = ProjectionMatcher::new(16, DIM).unwrap();
        let mut out = MatchBuffer::with_capacity(16);
        let pose = Pose::identity();
        let stats = matcher
            .match_by_projection(
                &camera(),
                &pose,
                keypoints,
                descriptors,
                &blocks,
                xyz,
                search,
                &mut out,
            )
            .unwrap();
        assert_eq!(
            stats.matched + stats.rejected_by_ratio + stats.truncated,
            keypoints.len()
        );
        out.as_slice().to_vec()
    }

    #[test]
    fn a_point_matches_the_keypoint_at_its_projection_not_a_look_alike_elsewhere() {
        let keypoints = [[100.0, 100.0], [400.0, 300.0]];
        let descriptors = [unit(0, 0.0), unit(0, 0.0)].concat();
        let matches = run(
            &keypoints,
            &descriptors,
            &unit(0, 0.1),
            &[7],
            &[
                [0.0; 3],
                [0.0; 3],
                [0.0; 3],
                [0.0; 3],
                [0.0; 3],
                [0.0; 3],
                [0.0; 3],
                point_at([403.0, 304.0], 2.0),
            ],
            &SEARCH,
        );
        assert_eq!(matches.len(), 1, "{matches:?}");
        assert_eq!(
            (matches[0].query, matches[0].point, matches[0].db_row),
            (1, 7, 100)
        );
    }

    #[test]
    fn two_look_alike_points_near_a_keypoint_fail_the_ratio_test_unless_they_are_one_point() {
        let keypoints = [[200.0, 200.0]];
        let rows = [unit(0, 0.100), unit(0, 0.105)].concat();
        let xyz = [point_at([202.0, 200.0], 3.0), point_at([198.0, 201.0], 3.0)];
        assert!(run(&keypoints, &unit(0, 0.0), &rows, &[0, 1], &xyz, &SEARCH).is_empty());
        let one_point = run(&keypoints, &unit(0, 0.0), &rows, &[0, 0], &xyz, &SEARCH);
        assert_eq!(one_point.len(), 1);
        assert_eq!((one_point[0].point, one_point[0].db_row), (0, 100));
        // A distinctive nearest row passes against a different second one.
        let rows = [unit(0, 0.10), unit(1, 0.0)].concat();
        let distinct = run(&keypoints, &unit(0, 0.0), &rows, &[0, 1], &xyz, &SEARCH);
        assert_eq!(distinct.len(), 1);
        assert_eq!(distinct[0].point, 0);
    }

    #[test]
    fn a_lone_candidate_is_accepted_only_within_the_distance_limit() {
        let keypoints = [[320.0, 240.0]];
        let xyz = [point_at([321.0, 241.0], 1.0)];
        // unit(0, 1.0) is 45 degrees from the keypoint: distance 0.77.
        let lone = |search| run(&keypoints, &unit(0, 0.0), &unit(0, 1.0), &[0], &xyz, search);
        assert_eq!(lone(&SEARCH).len(), 1);
        let strict = ProjectionSearch {
            max_distance: 0.5,
            ..SEARCH
        };
        assert!(lone(&strict).is_empty());
    }

    #[test]
    fn points_behind_the_camera_beyond_the_radius_or_unknown_are_skipped() {
        let keypoints = [[320.0, 240.0]];
        let rows = [unit(0, 0.0), unit(0, 0.0), unit(0, 0.0)].concat();
        let behind = [0.0, 0.0, -2.0];
        let far = point_at([330.0, 240.0], 2.0);
        // Point 2 has no coordinates.
        assert!(
            run(
                &keypoints,
                &unit(0, 0.0),
                &rows,
                &[0, 1, 2],
                &[behind, far],
                &SEARCH
            )
            .is_empty()
        );
    }

    /// The grid must find exactly what comparing every keypoint with every projection finds.
    #[test]
    fn the_grid_search_agrees_with_comparing_every_pair() {
        let mut rng = TestRng::new(42);
        let camera = camera();
        let pose = Pose::identity();
        let n_keypoints = 300;
        let n_rows = 900;
        let keypoints: Vec<[f32; 2]> = (0..n_keypoints)
            .map(|_| [rng.uniform() * 660.0 - 10.0, rng.uniform() * 500.0 - 10.0])
            .collect();
        let descriptors = random_unit_rows(&mut rng, n_keypoints, DIM);
        let rows = random_unit_rows(&mut rng, n_rows, DIM);
        let n_points = 400;
        let xyz: Vec<[f32; 3]> = (0..n_points)
            .map(|_| {
                point_at(
                    [rng.uniform() * 700.0 - 30.0, rng.uniform() * 540.0 - 30.0],
                    1.0 + rng.uniform() * 5.0,
                )
            })
            .collect();
        let row_points: Vec<u32> = (0..n_rows)
            .map(|_| rng.below(n_points as u32 + 5))
            .collect();
        let search = ProjectionSearch {
            radius_px: 12.0,
            ratio: 0.95,
            max_distance: 1.2,
        };
        let blocks = [
            RowBlock {
                first_row: 0,
                points: &row_points[..500],
                descriptors: DbDescriptors::F32(&rows[..500 * DIM]),
            },
            RowBlock {
                first_row: 1000,
                points: &row_points[500..],
                descriptors: DbDescriptors::F32(&rows[500 * DIM..]),
            },
        ];
        let mut matcher = ProjectionMatcher::new(n_keypoints, DIM).unwrap();
        let mut out = MatchBuffer::with_capacity(n_keypoints);
        let mut search_all = |out: &mut MatchBuffer| {
            out.clear();
            matcher
                .match_by_projection(
                    &camera,
                    &pose,
                    &keypoints,
                    &descriptors,
                    &blocks,
                    &xyz,
                    &search,
                    out,
                )
                .unwrap();
        };
        search_all(&mut out);

        // The reference: every keypoint against every row's projection.
        let mut expected = Vec::new();
        for (k, kp) in keypoints.iter().enumerate() {
            let mut found = Candidates::EMPTY;
            for block in &blocks {
                for (offset, &point) in block.points.iter().enumerate() {
                    let Some(p) = xyz.get(point as usize) else {
                        continue;
                    };
                    let world = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                    let Some(px) = camera.project(&world) else {
                        continue;
                    };
                    let (dx, dy) = (kp[0] - px.x as f32, kp[1] - px.y as f32);
                    if dx * dx + dy * dy <= search.radius_px * search.radius_px {
                        let query = &descriptors[k * DIM..(k + 1) * DIM];
                        let dot = block.descriptors.row_dot(query, offset, DIM);
                        found.offer(dot, point, block.first_row + offset as u32);
                    }
                }
            }
            expected.extend(found.accepted(k as u32, &search));
        }
        assert!(
            expected.len() > 20,
            "the case must exercise the search: {}",
            expected.len()
        );
        assert_eq!(out.as_slice(), expected.as_slice());

        // And a second call on the same workspace allocates nothing.
        let (allocations, ()) = allocations_during(|| search_all(&mut out));
        assert_eq!(allocations, 0);
    }

    #[test]
    fn bad_input_is_refused_with_its_reason() {
        let mut matcher = ProjectionMatcher::new(1, DIM).unwrap();
        let mut out = MatchBuffer::with_capacity(2);
        let (camera, pose) = (camera(), Pose::identity());
        let two = [[1.0, 1.0], [2.0, 2.0]];
        let descriptors = [unit(0, 0.0), unit(0, 0.0)].concat();
        let mut refuse =
            |keypoints: &[[f32; 2]], descriptors: &[f32], search: &ProjectionSearch| {
                matcher
                    .match_by_projection(
                        &camera,
                        &pose,
                        keypoints,
                        descriptors,
                        &[],
                        &[],
                        search,
                        &mut out,
                    )
                    .unwrap_err()
            };
        assert_eq!(
            refuse(&two, &descriptors, &SEARCH),
            MatchError::TooManyQueries {
                queries: 2,
                capacity: 1
            }
        );
        let zero = ProjectionSearch {
            radius_px: 0.0,
            ..SEARCH
        };
        assert_eq!(
            refuse(&two[..1], &descriptors[..DIM], &zero),
            MatchError::InvalidRadius(0.0)
        );
        assert_eq!(
            refuse(&two[..1], &descriptors, &SEARCH),
            MatchError::KeypointCountMismatch {
                keypoints: 1,
                descriptors: 2
            }
        );
        assert_eq!(
            ProjectionMatcher::new(4, 0).unwrap_err(),
            MatchError::ZeroDimension
        );
    }
}
