//! The pair rule on the real fountain-P11 poses: 11 images on an arc, 7–16° apart.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use hfmap::input::{SceneSource, load_references};
use hfmap::pairs::{PairParams, pose_pairs, scene_depths};

#[test]
fn fountain_neighbours_are_pairs_and_the_ends_of_the_arc_are_not() {
    let Some(dir) = common::dataset("strecha/fountain-P11") else {
        return;
    };
    let mut source = SceneSource::dataset(&dir).unwrap();
    source.references = None; // all 11 images, in model order 0000..0010
    let set = load_references(&[source]).unwrap();
    assert_eq!(set.images.len(), 11);
    let views = set.views();
    // The fountain is about 8–11 m in front of every camera.
    for d in scene_depths(&views) {
        assert!((7.0..12.0).contains(&d), "{d}");
    }
    let pairs = pose_pairs(&views, &PairParams::default());
    for i in 0..10u32 {
        assert!(
            pairs.contains(&(i, i + 1)),
            "neighbours {i}, {} missing from {pairs:?}",
            i + 1
        );
        assert!(
            pairs.contains(&(i.min(8), i.min(8) + 2)),
            "second neighbours missing from {pairs:?}"
        );
    }
    // 0000 and 0010 look 108° apart; 0000 and 0007 69°.
    for (a, b) in [(0, 10), (0, 9), (0, 8), (0, 7), (1, 10)] {
        assert!(
            !pairs.contains(&(a, b)),
            "{a}-{b} should not be a pair: {pairs:?}"
        );
    }
    // Every pair is within the view angle; the ends of the arc have the fewest partners.
    let degree = |i: u32| pairs.iter().filter(|p| p.0 == i || p.1 == i).count();
    eprintln!("pairs: {pairs:?}");
    eprintln!("partners: {:?}", (0..11).map(degree).collect::<Vec<_>>());
    assert!(degree(0) >= 2 && degree(0) < degree(5) && degree(10) < degree(5));
}
