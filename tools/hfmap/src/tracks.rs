//! Tracks: connected components of verified matches over `(image, keypoint)` nodes.
//!
//! A plain union-find can chain `(1, 5) – (2, 7) – (1, 9)` into one track holding two
//! keypoints of image 1, which no single 3D point explains. Instead of dropping such tracks
//! whole, matches are merged best first (smallest Sampson distance) and a merge that would put
//! two keypoints of one image into a track is refused. That splits an inconsistent component
//! along its weakest links, and every track is consistent by construction.

use std::collections::HashMap;

use crate::verify::PairMatches;

/// Observations `(image, keypoint)` of one track, ascending by image (one per image).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Track {
    pub observations: Vec<(u32, u32)>,
}

/// What track building did with the verified matches.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TrackStats {
    /// Verified matches considered.
    pub matches: usize,
    /// Matches whose two keypoints were already in one track.
    pub redundant: usize,
    /// Matches refused because the merge would give a track two keypoints of one image.
    pub conflicting: usize,
    pub tracks: usize,
}

struct Forest {
    parent: Vec<u32>,
    /// For roots: the sorted images of the set; empty for a singleton (its own image).
    images: Vec<Vec<u32>>,
}

impl Forest {
    fn find(&mut self, mut node: u32) -> u32 {
        let mut root = node;
        while self.parent[root as usize] != root {
            root = self.parent[root as usize];
        }
        while self.parent[node as usize] != root {
            let next = self.parent[node as usize];
            self.parent[node as usize] = root;
            node = next;
        }
        root
    }

    fn take_images(&mut self, root: u32, own_image: u32) -> Vec<u32> {
        let images = std::mem::take(&mut self.images[root as usize]);
        if images.is_empty() {
            vec![own_image]
        } else {
            images
        }
    }
}

/// Sorted-list intersection test.
fn disjoint(a: &[u32], b: &[u32]) -> bool {
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => return false,
        }
    }
    true
}

fn merge_sorted(a: Vec<u32>, b: Vec<u32>) -> Vec<u32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if a[i] < b[j] {
            out.push(a[i]);
            i += 1;
        } else {
            out.push(b[j]);
            j += 1;
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}

/// Builds consistent tracks from the verified matches of all pairs. `keypoints_per_image[i]`
/// is image `i`'s keypoint count (matches refer to keypoint indices below it). Tracks come
/// ordered by their first observation, so points stored in this order are clustered by image.
pub fn build_tracks(
    keypoints_per_image: &[usize],
    pairs: &[PairMatches],
) -> (Vec<Track>, TrackStats) {
    let mut offsets = Vec::with_capacity(keypoints_per_image.len() + 1);
    let mut total = 0u64;
    offsets.push(0u64);
    for &n in keypoints_per_image {
        total += n as u64;
        offsets.push(total);
    }
    let node = |image: u32, kp: u32| -> Option<u32> {
        let i = image as usize;
        (i < keypoints_per_image.len() && (kp as usize) < keypoints_per_image[i])
            .then(|| u32::try_from(offsets[i] + u64::from(kp)).ok())
            .flatten()
    };
    let image_of =
        |node: u32| -> u32 { (offsets.partition_point(|&o| o <= u64::from(node)) - 1) as u32 };

    // (sampson, node_a, node_b); ties broken by node ids so the result is deterministic.
    let mut edges: Vec<(f64, u32, u32)> = Vec::new();
    for pm in pairs {
        for m in &pm.verified {
            if let (Some(a), Some(b)) = (node(pm.pair.a, m.kp_a), node(pm.pair.b, m.kp_b)) {
                edges.push((m.sampson_px, a.min(b), a.max(b)));
            }
        }
    }
    edges.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));

    let n_nodes = usize::try_from(total)
        .unwrap_or(usize::MAX)
        .min(u32::MAX as usize);
    let mut forest = Forest {
        parent: (0..n_nodes as u32).collect(),
        images: vec![Vec::new(); n_nodes],
    };
    let mut stats = TrackStats {
        matches: edges.len(),
        ..TrackStats::default()
    };
    for &(_, a, b) in &edges {
        let (ra, rb) = (forest.find(a), forest.find(b));
        if ra == rb {
            stats.redundant += 1;
            continue;
        }
        let images_a = forest.take_images(ra, image_of(ra));
        let images_b = forest.take_images(rb, image_of(rb));
        if !disjoint(&images_a, &images_b) {
            stats.conflicting += 1;
            forest.images[ra as usize] = images_a;
            forest.images[rb as usize] = images_b;
            continue;
        }
        let (root, child) = if images_a.len() >= images_b.len() {
            (ra, rb)
        } else {
            (rb, ra)
        };
        forest.parent[child as usize] = root;
        forest.images[root as usize] = merge_sorted(images_a, images_b);
    }

    let mut groups: HashMap<u32, Vec<(u32, u32)>> = HashMap::new();
    let mut touched: Vec<u32> = edges.iter().flat_map(|&(_, a, b)| [a, b]).collect();
    touched.sort_unstable();
    touched.dedup();
    for node in touched {
        let root = forest.find(node);
        let image = image_of(node);
        let kp = (u64::from(node) - offsets[image as usize]) as u32;
        groups.entry(root).or_default().push((image, kp));
    }
    let mut tracks: Vec<Track> = groups
        .into_values()
        .filter(|obs| obs.len() >= 2)
        .map(|mut observations| {
            observations.sort_unstable();
            Track { observations }
        })
        .collect();
    tracks.sort_unstable_by(|x, y| x.observations.cmp(&y.observations));
    stats.tracks = tracks.len();
    (tracks, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::ImagePair;
    use crate::verify::TwoViewMatch;

    fn pair(a: u32, b: u32, matches: &[(u32, u32, f64)]) -> PairMatches {
        PairMatches {
            pair: ImagePair {
                a,
                b,
                by_pose: true,
                by_retrieval: false,
            },
            putative: matches.len(),
            verified: matches
                .iter()
                .map(|&(kp_a, kp_b, sampson_px)| TwoViewMatch {
                    kp_a,
                    kp_b,
                    sampson_px,
                })
                .collect(),
        }
    }

    #[test]
    fn matches_chain_into_one_track_across_pairs() {
        let pairs = [
            pair(0, 1, &[(3, 4, 0.1)]),
            pair(1, 2, &[(4, 0, 0.2)]),
            pair(0, 2, &[(3, 0, 0.3)]),
        ];
        let (tracks, stats) = build_tracks(&[5, 5, 5], &pairs);
        assert_eq!(
            tracks,
            vec![Track {
                observations: vec![(0, 3), (1, 4), (2, 0)]
            }]
        );
        assert_eq!(
            (
                stats.matches,
                stats.redundant,
                stats.conflicting,
                stats.tracks
            ),
            (3, 1, 0, 1)
        );
    }

    #[test]
    fn a_chain_with_two_keypoints_of_one_image_is_split_at_its_weakest_link() {
        // (0,1)–(1,1)–(0,2): the weak (1,1)–(0,2) link would put keypoints 1 and 2 of image 0
        // into one track; it is refused and (0,2) stays with its strong partner in image 2.
        let pairs = [
            pair(0, 1, &[(1, 1, 0.1), (2, 1, 2.5)]),
            pair(0, 2, &[(2, 7, 0.2)]),
        ];
        let (tracks, stats) = build_tracks(&[3, 3, 8], &pairs);
        assert_eq!(stats.conflicting, 1);
        assert_eq!(
            tracks,
            vec![
                Track {
                    observations: vec![(0, 1), (1, 1)]
                },
                Track {
                    observations: vec![(0, 2), (2, 7)]
                }
            ]
        );
        for track in &tracks {
            let mut images: Vec<u32> = track.observations.iter().map(|o| o.0).collect();
            images.dedup();
            assert_eq!(images.len(), track.observations.len());
        }
    }

    #[test]
    fn out_of_range_keypoints_are_ignored() {
        let (tracks, stats) = build_tracks(&[2, 2], &[pair(0, 1, &[(0, 9, 0.1), (1, 1, 0.2)])]);
        assert_eq!(
            tracks,
            vec![Track {
                observations: vec![(0, 1), (1, 1)]
            }]
        );
        assert_eq!(stats.matches, 1);
    }

    #[test]
    fn tracks_are_ordered_by_first_observation() {
        let pairs = [
            pair(1, 2, &[(0, 0, 0.1)]),
            pair(0, 1, &[(5, 3, 0.1)]),
            pair(0, 2, &[(1, 4, 0.1)]),
        ];
        let (tracks, _) = build_tracks(&[6, 6, 6], &pairs);
        let firsts: Vec<(u32, u32)> = tracks.iter().map(|t| t.observations[0]).collect();
        assert_eq!(firsts, vec![(0, 1), (0, 5), (1, 0)]);
    }
}
