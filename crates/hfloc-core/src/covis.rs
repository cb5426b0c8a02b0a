//! Covisibility clustering of retrieved priors into places (HF-Net section 3.3).
//!
//! A place is a connected component of the graph whose nodes are the prior frames and whose
//! edges join two priors that observe at least one common 3D point. Matching then runs per
//! place, against the points that place observes, best place first.
//!
//! [`CovisClusterer`] holds a per-image label array and a per-point visited bitmap sized to
//! the map once; each call resets only the entries it touched, so a frame costs time in
//! proportion to the priors' observations, never to the map size, and nothing allocates.

use crate::retrieval::{MAX_PRIORS, Prior};

/// Label of an image that is not a prior of the current call.
const NOT_A_PRIOR: u8 = u8::MAX;
// Prior indices are stored in a u8 label array.
const _: () = assert!(MAX_PRIORS < NOT_A_PRIOR as usize);

/// Map ids that do not exist in the map the clusterer was sized for.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CovisError {
    /// An image id at or past the number of images.
    #[error("image id {image} is out of range for a map of {num_images} images")]
    ImageOutOfRange {
        /// Offending id.
        image: u32,
        /// Images in the map.
        num_images: usize,
    },
    /// A point id at or past the number of points.
    #[error(
        "3D point id {point} (observed by image {image}) is out of range for a map of {num_points} points"
    )]
    PointOutOfRange {
        /// Offending id.
        point: u32,
        /// Image whose observation list holds it.
        image: u32,
        /// Points in the map.
        num_points: usize,
    },
}

/// A group of covisible prior frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Place {
    /// Image ids of the member priors, in retrieval rank order, without duplicates.
    pub frames: heapless::Vec<u32, MAX_PRIORS>,
    /// Highest retrieval score among the members.
    pub best_score: f32,
    /// Rank (index in the priors slice) of the member with that score.
    pub best_rank: u32,
}

/// Outcome of one clustering call beyond the places themselves.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClusterStats {
    /// Priors clustered (the first [`MAX_PRIORS`] of the slice).
    pub priors_used: usize,
    /// Priors past [`MAX_PRIORS`], ignored (the lowest-ranked ones).
    pub priors_dropped: usize,
}

/// Reusable covisibility clustering workspace for one map.
#[derive(Debug, Clone)]
pub struct CovisClusterer {
    /// Per image: its index among the current priors, or [`NOT_A_PRIOR`].
    image_prior: Vec<u8>,
    /// Per point: visited in the current call.
    point_seen: Vec<u64>,
    num_points: usize,
}

impl CovisClusterer {
    /// Sizes the workspace for a map of `num_images` images and `num_points` 3D points
    /// (one byte per image, one bit per point).
    pub fn new(num_images: usize, num_points: usize) -> Self {
        Self {
            image_prior: vec![NOT_A_PRIOR; num_images],
            point_seen: vec![0; num_points.div_ceil(64)],
            num_points,
        }
    }

    /// Number of images the workspace was sized for.
    pub fn num_images(&self) -> usize {
        self.image_prior.len()
    }

    /// Number of points the workspace was sized for.
    pub fn num_points(&self) -> usize {
        self.num_points
    }

    /// Groups `priors` (in retrieval order) into places written to `out` (cleared first),
    /// ordered by best retrieval score, ties by the rank of that best prior.
    ///
    /// `image_points(image)` lists the 3D points an image observes and `point_images(point)`
    /// the images observing a point (the map's two observation indices). Two priors are
    /// joined when some point of one is observed by the other; a prior that observes no
    /// point, or only points no other prior sees, forms a place of its own. A repeated image
    /// joins its first occurrence. Only the first [`MAX_PRIORS`] priors are used.
    ///
    /// Each point is expanded once per call (the visited bitmap), so the cost is the sum of
    /// the priors' observation lists plus the observers of their distinct points.
    pub fn cluster<'a, 'b>(
        &mut self,
        priors: &[Prior],
        image_points: impl Fn(u32) -> &'a [u32],
        point_images: impl Fn(u32) -> &'b [u32],
        out: &mut heapless::Vec<Place, MAX_PRIORS>,
    ) -> Result<ClusterStats, CovisError> {
        out.clear();
        let used = priors.len().min(MAX_PRIORS);
        let stats = ClusterStats {
            priors_used: used,
            priors_dropped: priors.len() - used,
        };
        let priors = &priors[..used];
        for prior in priors {
            self.check_image(prior.image)?;
        }

        let mut forest = Forest::new();
        let mut duplicate = [false; MAX_PRIORS];
        for (index, prior) in priors.iter().enumerate() {
            let label = &mut self.image_prior[prior.image as usize];
            if *label == NOT_A_PRIOR {
                // `index < MAX_PRIORS < NOT_A_PRIOR` (checked at compile time).
                *label = index as u8;
            } else {
                forest.union(index, usize::from(*label));
                duplicate[index] = true;
            }
        }

        let joined = self.join_covisible(
            priors,
            &duplicate,
            &image_points,
            &point_images,
            &mut forest,
        );

        // Reset exactly what was touched: the priors' labels and their points' bits.
        for (prior, _) in priors.iter().zip(&duplicate).filter(|(_, dup)| !**dup) {
            for &point in image_points(prior.image) {
                self.unmark(point);
            }
        }
        for prior in priors {
            self.image_prior[prior.image as usize] = NOT_A_PRIOR;
        }
        joined?;

        let mut place_of_root = [u8::MAX; MAX_PRIORS];
        for (rank, prior) in priors.iter().enumerate() {
            let root = forest.find(rank);
            let score = if prior.score.is_nan() {
                f32::NEG_INFINITY
            } else {
                prior.score
            };
            // `u8::MAX` (no place yet) is past any place index, so `get_mut` says None.
            match out.get_mut(usize::from(place_of_root[root])) {
                Some(place) => {
                    if !duplicate[rank] {
                        // Never full: a place holds at most `used ≤ MAX_PRIORS` frames.
                        let _ = place.frames.push(prior.image);
                    }
                    if score > place.best_score {
                        place.best_score = score;
                        place.best_rank = rank as u32;
                    }
                }
                None => {
                    let mut frames = heapless::Vec::new();
                    // Never full: capacity MAX_PRIORS, first element; likewise `out` holds at
                    // most one place per prior.
                    let _ = frames.push(prior.image);
                    place_of_root[root] = out.len() as u8;
                    let _ = out.push(Place {
                        frames,
                        best_score: score,
                        best_rank: rank as u32,
                    });
                }
            }
        }
        out.sort_unstable_by(|a, b| {
            b.best_score
                .total_cmp(&a.best_score)
                .then(a.best_rank.cmp(&b.best_rank))
        });
        Ok(stats)
    }

    /// Writes the distinct 3D points observed by `place` into `out`, frame by frame in the
    /// place's order and, within a frame, in its observation order (first occurrence wins).
    /// Returns the count written and whether points were left out because `out` was full;
    /// truncation therefore always keeps the same prefix.
    pub fn gather_place_points<'a>(
        &mut self,
        place: &Place,
        image_points: impl Fn(u32) -> &'a [u32],
        out: &mut [u32],
    ) -> Result<(usize, bool), CovisError> {
        let mut count = 0;
        let mut truncated = false;
        let mut failure = None;
        'frames: for &image in &place.frames {
            if let Err(error) = self.check_image(image) {
                failure = Some(error);
                break;
            }
            for &point in image_points(image) {
                if point as usize >= self.num_points {
                    failure = Some(self.point_error(point, image));
                    break 'frames;
                }
                if self.is_marked(point) {
                    continue;
                }
                let Some(slot) = out.get_mut(count) else {
                    truncated = true;
                    break 'frames;
                };
                self.mark(point);
                *slot = point;
                count += 1;
            }
        }
        // The output doubles as the touched list.
        for &point in &out[..count] {
            self.unmark(point);
        }
        match failure {
            Some(error) => Err(error),
            None => Ok((count, truncated)),
        }
    }

    /// Unions every pair of priors that share a point. Leaves marks for the caller to reset.
    fn join_covisible<'a, 'b>(
        &mut self,
        priors: &[Prior],
        duplicate: &[bool; MAX_PRIORS],
        image_points: &impl Fn(u32) -> &'a [u32],
        point_images: &impl Fn(u32) -> &'b [u32],
        forest: &mut Forest,
    ) -> Result<(), CovisError> {
        for (index, prior) in priors.iter().enumerate() {
            if duplicate[index] {
                continue;
            }
            for &point in image_points(prior.image) {
                if point as usize >= self.num_points {
                    return Err(self.point_error(point, prior.image));
                }
                if self.is_marked(point) {
                    continue;
                }
                self.mark(point);
                for &observer in point_images(point) {
                    let label = self
                        .check_image(observer)
                        .map(|()| self.image_prior[observer as usize])?;
                    if label != NOT_A_PRIOR {
                        forest.union(index, usize::from(label));
                    }
                }
            }
        }
        Ok(())
    }

    fn check_image(&self, image: u32) -> Result<(), CovisError> {
        if (image as usize) < self.image_prior.len() {
            Ok(())
        } else {
            Err(CovisError::ImageOutOfRange {
                image,
                num_images: self.image_prior.len(),
            })
        }
    }

    fn point_error(&self, point: u32, image: u32) -> CovisError {
        CovisError::PointOutOfRange {
            point,
            image,
            num_points: self.num_points,
        }
    }

    /// Callers guarantee `point < num_points`.
    fn is_marked(&self, point: u32) -> bool {
        self.point_seen[point as usize / 64] & (1 << (point % 64)) != 0
    }

    fn mark(&mut self, point: u32) {
        self.point_seen[point as usize / 64] |= 1 << (point % 64);
    }

    /// Tolerates out-of-range ids so cleanup after an error can walk the same lists.
    fn unmark(&mut self, point: u32) {
        if let Some(word) = self.point_seen.get_mut(point as usize / 64) {
            *word &= !(1 << (point % 64));
        }
    }
}

/// Union-find over at most [`MAX_PRIORS`] prior indices; the root of a set is its lowest
/// index.
#[derive(Debug)]
struct Forest {
    parent: [u8; MAX_PRIORS],
}

impl Forest {
    fn new() -> Self {
        let mut parent = [0u8; MAX_PRIORS];
        for (index, p) in parent.iter_mut().enumerate() {
            *p = index as u8;
        }
        Self { parent }
    }

    fn find(&mut self, mut node: usize) -> usize {
        while usize::from(self.parent[node]) != node {
            let grandparent = self.parent[usize::from(self.parent[node])];
            self.parent[node] = grandparent;
            node = usize::from(grandparent);
        }
        node
    }

    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        let (low, high) = if ra < rb { (ra, rb) } else { (rb, ra) };
        self.parent[high] = low as u8;
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::matching::test_support::allocations_during;

    /// A toy map: per-image observation lists and the inverted index built from them.
    struct ToyMap {
        image_points: Vec<Vec<u32>>,
        point_images: Vec<Vec<u32>>,
    }

    impl ToyMap {
        fn new(image_points: Vec<Vec<u32>>, num_points: usize) -> Self {
            let mut point_images = vec![Vec::new(); num_points];
            for (image, points) in image_points.iter().enumerate() {
                for &p in points {
                    point_images[p as usize].push(image as u32);
                }
            }
            Self {
                image_points,
                point_images,
            }
        }

        fn clusterer(&self) -> CovisClusterer {
            CovisClusterer::new(self.image_points.len(), self.point_images.len())
        }

        fn cluster(
            &self,
            clusterer: &mut CovisClusterer,
            priors: &[Prior],
        ) -> heapless::Vec<Place, MAX_PRIORS> {
            let mut out = heapless::Vec::new();
            clusterer
                .cluster(
                    priors,
                    |i| self.image_points[i as usize].as_slice(),
                    |p| self.point_images[p as usize].as_slice(),
                    &mut out,
                )
                .unwrap();
            out
        }
    }

    fn priors(list: &[(u32, f32)]) -> Vec<Prior> {
        list.iter()
            .map(|&(image, score)| Prior { image, score })
            .collect()
    }

    fn frames(places: &[Place]) -> Vec<Vec<u32>> {
        places.iter().map(|p| p.frames.to_vec()).collect()
    }

    #[test]
    fn clustering_and_gathering_do_not_allocate() {
        let map = ToyMap::new(vec![vec![0, 1], vec![1, 2], vec![4, 5], vec![5, 6]], 7);
        let mut clusterer = map.clusterer();
        let priors = priors(&[(0, 0.9), (2, 0.8), (1, 0.7), (3, 0.6)]);
        let mut places = heapless::Vec::new();
        let mut points = [0u32; 16];
        let (allocations, ()) = allocations_during(|| {
            clusterer
                .cluster(
                    &priors,
                    |i| map.image_points[i as usize].as_slice(),
                    |p| map.point_images[p as usize].as_slice(),
                    &mut places,
                )
                .unwrap();
            clusterer
                .gather_place_points(
                    &places[0],
                    |i| map.image_points[i as usize].as_slice(),
                    &mut points,
                )
                .unwrap();
        });
        assert_eq!(allocations, 0);
        assert_eq!(places.len(), 2);
    }

    #[test]
    fn disjoint_components_become_separate_places() {
        // Images 0,1 share point 1; images 2,3 share point 5.
        let map = ToyMap::new(vec![vec![0, 1], vec![1, 2], vec![4, 5], vec![5, 6]], 7);
        let mut clusterer = map.clusterer();
        let places = map.cluster(
            &mut clusterer,
            &priors(&[(0, 0.9), (2, 0.8), (1, 0.7), (3, 0.6)]),
        );
        assert_eq!(frames(&places), vec![vec![0, 1], vec![2, 3]]);
        assert_eq!((places[1].best_rank, places[1].best_score), (1, 0.8));
    }

    #[test]
    fn chains_connect_through_different_points() {
        // A–B via point 1, B–C via point 3; A and C share nothing.
        let map = ToyMap::new(vec![vec![0, 1], vec![1, 2, 3], vec![3, 4]], 5);
        let mut clusterer = map.clusterer();
        let places = map.cluster(&mut clusterer, &priors(&[(2, 0.9), (0, 0.8), (1, 0.1)]));
        assert_eq!(frames(&places), vec![vec![2, 0, 1]]);
        // Without B, A and C fall apart.
        let places = map.cluster(&mut clusterer, &priors(&[(2, 0.9), (0, 0.8)]));
        assert_eq!(frames(&places), vec![vec![2], vec![0]]);
    }

    #[test]
    fn covisibility_with_non_prior_images_does_not_join() {
        // 0 and 2 are both connected to image 1 only; 1 is not a prior.
        let map = ToyMap::new(vec![vec![0], vec![0, 1], vec![1]], 2);
        let mut clusterer = map.clusterer();
        let places = map.cluster(&mut clusterer, &priors(&[(0, 0.5), (2, 0.4)]));
        assert_eq!(frames(&places), vec![vec![0], vec![2]]);
    }

    #[test]
    fn prior_without_points_forms_its_own_place() {
        let map = ToyMap::new(vec![vec![0], vec![], vec![0]], 1);
        let mut clusterer = map.clusterer();
        let places = map.cluster(&mut clusterer, &priors(&[(1, 0.9), (0, 0.8), (2, 0.7)]));
        assert_eq!(frames(&places), vec![vec![1], vec![0, 2]]);
    }

    #[test]
    fn places_are_ordered_by_best_score_then_rank() {
        let map = ToyMap::new(vec![vec![0], vec![1], vec![2], vec![0]], 3);
        let mut clusterer = map.clusterer();
        // Unsorted scores: place {0,3} has best 0.95 at rank 3; {1} and {2} tie at 0.5.
        let places = map.cluster(
            &mut clusterer,
            &priors(&[(0, 0.1), (2, 0.5), (1, 0.5), (3, 0.95)]),
        );
        assert_eq!(frames(&places), vec![vec![0, 3], vec![2], vec![1]]);
        assert_eq!(
            places
                .iter()
                .map(|p| (p.best_rank, p.best_score))
                .collect::<Vec<_>>(),
            vec![(3, 0.95), (1, 0.5), (2, 0.5)]
        );
    }

    #[test]
    fn repeated_images_and_excess_priors_are_handled_deterministically() {
        let map = ToyMap::new((0..40).map(|i| vec![i]).collect(), 40);
        let mut clusterer = map.clusterer();
        let mut list: Vec<(u32, f32)> = (0..40).map(|i| (i, 1.0 - i as f32 / 100.0)).collect();
        list[5] = (0, 0.96); // image 0 again
        let mut out = heapless::Vec::new();
        let stats = clusterer
            .cluster(
                &priors(&list),
                |i| map.image_points[i as usize].as_slice(),
                |p| map.point_images[p as usize].as_slice(),
                &mut out,
            )
            .unwrap();
        assert_eq!(
            stats,
            ClusterStats {
                priors_used: 32,
                priors_dropped: 8
            }
        );
        assert_eq!(out.len(), 31, "32 priors, one repeated image");
        assert_eq!(out[0].frames.to_vec(), vec![0]);
    }

    #[test]
    fn state_is_fully_reset_between_calls() {
        let map = ToyMap::new(vec![vec![0, 1], vec![1], vec![2], vec![2, 0]], 3);
        let mut clusterer = map.clusterer();
        let first = map.cluster(&mut clusterer, &priors(&[(0, 0.9), (1, 0.8)]));
        map.cluster(&mut clusterer, &priors(&[(2, 0.9), (3, 0.8), (0, 0.1)]));
        let again = map.cluster(&mut clusterer, &priors(&[(0, 0.9), (1, 0.8)]));
        assert_eq!(first, again);
        assert!(clusterer.image_prior.iter().all(|&l| l == NOT_A_PRIOR));
        assert!(clusterer.point_seen.iter().all(|&w| w == 0));
    }

    #[test]
    fn gathered_points_are_distinct_ordered_and_truncate_deterministically() {
        let map = ToyMap::new(vec![vec![4, 1, 2], vec![2, 3, 1, 0], vec![5]], 6);
        let mut clusterer = map.clusterer();
        let places = map.cluster(&mut clusterer, &priors(&[(1, 0.9), (0, 0.8)]));
        let place = &places[0];
        let points_of = |i: u32| map.image_points[i as usize].as_slice();
        let mut out = [0u32; 8];
        let (count, truncated) = clusterer
            .gather_place_points(place, points_of, &mut out)
            .unwrap();
        assert_eq!((&out[..count], truncated), (&[2, 3, 1, 0, 4][..], false));
        for _ in 0..2 {
            let mut small = [0u32; 3];
            let (count, truncated) = clusterer
                .gather_place_points(place, points_of, &mut small)
                .unwrap();
            assert_eq!((&small[..count], truncated), (&[2, 3, 1][..], true));
        }
        // Exactly full is not truncated.
        let mut exact = [0u32; 5];
        assert_eq!(
            clusterer
                .gather_place_points(place, points_of, &mut exact)
                .unwrap(),
            (5, false)
        );
        assert!(clusterer.point_seen.iter().all(|&w| w == 0));
    }

    #[test]
    fn out_of_range_ids_are_errors_and_leave_the_workspace_clean() {
        let map = ToyMap::new(vec![vec![0, 1], vec![1]], 2);
        let mut clusterer = map.clusterer();
        let mut out = heapless::Vec::new();
        let bad_image = clusterer.cluster(
            &priors(&[(0, 1.0), (7, 0.5)]),
            |_| &[][..],
            |_| &[][..],
            &mut out,
        );
        assert_eq!(
            bad_image,
            Err(CovisError::ImageOutOfRange {
                image: 7,
                num_images: 2
            })
        );
        let bad_points: [&[u32]; 2] = [&[0, 1], &[1, 9]];
        let bad_point = clusterer.cluster(
            &priors(&[(0, 1.0), (1, 0.5)]),
            |i| bad_points[i as usize],
            |p| map.point_images[p as usize].as_slice(),
            &mut out,
        );
        assert_eq!(
            bad_point,
            Err(CovisError::PointOutOfRange {
                point: 9,
                image: 1,
                num_points: 2
            })
        );
        assert!(clusterer.image_prior.iter().all(|&l| l == NOT_A_PRIOR));
        assert!(clusterer.point_seen.iter().all(|&w| w == 0));
        let place = Place {
            frames: heapless::Vec::from_slice(&[0, 1]).unwrap(),
            best_score: 1.0,
            best_rank: 0,
        };
        let mut points = [0u32; 4];
        assert!(
            clusterer
                .gather_place_points(&place, |i| bad_points[i as usize], &mut points)
                .is_err()
        );
        assert!(clusterer.point_seen.iter().all(|&w| w == 0));
    }
}
