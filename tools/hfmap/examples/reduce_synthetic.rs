//! The reduce stage (tracks, triangulation, map writing) on a large synthetic scene, to
//! measure its peak memory against the number of observations (BENCHMARKS.md, "Sharded map
//! builds"): run it under `/usr/bin/time -v`.
//!
//! The scene is a street: `--images` pinhole cameras 1 m apart along x, looking at a wall of
//! points 8 to 12 m away. Each point is observed by the (up to) `--track` consecutive cameras
//! that see it, and every two of its observations are one verified match, as a top-k
//! covisibility pair list gives. Each image holds `--keypoints` keypoints (its observations
//! plus random distractors) with `--dim`-dimensional random descriptors, so the reduce holds
//! what a real one holds: every image's features and every pair's matches, in memory at once.
//! Not measured here: reading the shard files (the real reduce reads one shard at a time, so
//! its peak holds the decoded features, as this one does) and the network.
//!
//! ```text
//! cargo run --release --example reduce_synthetic -- --images 1000 --keypoints 2000 \
//!     --points 300000 --track 5 --dim 256 --model models/hfnet-fp32.onnx --out /tmp/s.hfmap
//! ```
#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use hfloc_core::camera::Camera;
use hfloc_core::pose::Pose;
use hfloc_core::rng::Rng;
use hfloc_map::map::{DescriptorEncoding, MapCamera};
use hfloc_net::DetectorConfig;
use hfloc_runtime::settings::ExtractorSettings;
use hfmap::assemble::{AssembleSettings, DEFAULT_STAND_IN_COS};
use hfmap::input::{ReferenceImage, ReferenceSet};
use hfmap::pairs::ImagePair;
use hfmap::report::StageSeconds;
use hfmap::stages::{ReduceSettings, reduce_stage, thread_pool};
use hfmap::triangulation::TriangulationParams;
use hfmap::verify::{PairMatches, PairMatching, TwoViewMatch};
use hfmap::{FeatureSet, ImageFeatures, View};
use nalgebra::Vector3;

const WIDTH: u32 = 1024;
const HEIGHT: u32 = 768;
const FOCAL: f64 = 800.0;

struct Args {
    images: usize,
    keypoints: usize,
    points: usize,
    track: usize,
    dim: usize,
    global_dim: usize,
    threads: usize,
    /// 0: stop after making the scene (the inputs' own memory, for comparison).
    reduce: usize,
    model: PathBuf,
    out: PathBuf,
}

fn parse() -> Result<Args> {
    let mut args = Args {
        images: 500,
        keypoints: 2000,
        points: 100_000,
        track: 5,
        dim: 256,
        global_dim: 256,
        threads: 2,
        reduce: 1,
        model: PathBuf::from("models/hfnet-fp32.onnx"),
        out: PathBuf::from("/tmp/reduce-synthetic.hfmap"),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        let n = || {
            value
                .parse::<usize>()
                .with_context(|| format!("{flag} {value}"))
        };
        match flag.as_str() {
            "--images" => args.images = n()?,
            "--keypoints" => args.keypoints = n()?,
            "--points" => args.points = n()?,
            "--track" => args.track = n()?,
            "--dim" => args.dim = n()?,
            "--global-dim" => args.global_dim = n()?,
            "--threads" => args.threads = n()?,
            "--reduce" => args.reduce = n()?,
            "--model" => args.model = PathBuf::from(&value),
            "--out" => args.out = PathBuf::from(&value),
            _ => bail!("unknown option {flag}"),
        }
    }
    if args.images < 2 || args.track < 2 {
        bail!("--images and --track must be at least 2");
    }
    Ok(args)
}

fn unit(rng: &mut Rng, dim: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
    v
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let args = parse()?;
    let start = Instant::now();
    let mut rng = Rng::new(7);
    let params = [
        FOCAL,
        FOCAL,
        f64::from(WIDTH) / 2.0,
        f64::from(HEIGHT) / 2.0,
    ];
    let camera = Camera::from_colmap("PINHOLE", WIDTH, HEIGHT, &params)?;
    let images: Vec<ReferenceImage> = (0..args.images)
        .map(|i| {
            let (qvec, tvec) = ([1.0, 0.0, 0.0, 0.0], [-(i as f64), 0.0, 0.0]);
            Ok(ReferenceImage {
                name: format!("street/{i:06}.jpg"),
                colmap_name: format!("{i:06}.jpg"),
                path: PathBuf::from(format!("{i:06}.jpg")),
                camera: 0,
                colmap_camera_id: 1,
                qvec,
                tvec,
                view: View {
                    camera,
                    pose: Pose::from_colmap(qvec, tvec)?,
                    scene: 0,
                },
            })
        })
        .collect::<Result<_>>()?;

    // Points on the wall, observed by up to `track` consecutive cameras that see them.
    let mut features: Vec<ImageFeatures> = vec![ImageFeatures::default(); args.images];
    let mut per_pair: BTreeMap<(u32, u32), Vec<TwoViewMatch>> = BTreeMap::new();
    let mut observations = 0usize;
    for _ in 0..args.points {
        let x = rng.uniform(0.0, args.images as f64 - 1.0);
        let p = Vector3::new(x, rng.uniform(-3.0, 3.0), rng.uniform(8.0, 12.0));
        let first = (x - rng.uniform(0.0, args.track as f64 - 1.0))
            .floor()
            .max(0.0) as usize;
        let mut seen: Vec<(u32, u32)> = Vec::with_capacity(args.track);
        for i in first..(first + args.track).min(args.images) {
            let f = &mut features[i];
            if f.keypoints.len() >= args.keypoints {
                continue;
            }
            let Some(px) = camera.project(&images[i].view.pose.transform_vector(&p)) else {
                continue;
            };
            if !camera.contains_pixel(&px) {
                continue;
            }
            seen.push((i as u32, f.keypoints.len() as u32));
            f.keypoints.push([px.x as f32, px.y as f32]);
        }
        if seen.len() < 2 {
            for &(i, _) in &seen {
                features[i as usize].keypoints.pop();
            }
            continue;
        }
        observations += seen.len();
        for (k, &(a, kp_a)) in seen.iter().enumerate() {
            for &(b, kp_b) in &seen[k + 1..] {
                per_pair.entry((a, b)).or_default().push(TwoViewMatch {
                    kp_a,
                    kp_b,
                    sampson_px: rng.uniform(0.0, 1.0),
                });
            }
        }
    }
    for f in &mut features {
        while f.keypoints.len() < args.keypoints {
            f.keypoints.push([
                rng.uniform(0.0, f64::from(WIDTH)) as f32,
                rng.uniform(0.0, f64::from(HEIGHT)) as f32,
            ]);
        }
        f.descriptors = (0..f.keypoints.len())
            .flat_map(|_| unit(&mut rng, args.dim))
            .collect();
        f.global = unit(&mut rng, args.global_dim);
    }
    let matched: Vec<PairMatches> = per_pair
        .into_iter()
        .map(|((a, b), verified)| PairMatches {
            pair: ImagePair {
                a,
                b,
                by_pose: true,
                by_retrieval: false,
            },
            putative: verified.len(),
            verified,
        })
        .collect();
    let n_matches: usize = matched.iter().map(|m| m.verified.len()).sum();
    println!(
        "synthetic scene: {} images x {} keypoints (D = {}), {observations} observations, {} pairs, \
         {n_matches} matches, made in {:.1} s",
        args.images,
        args.keypoints,
        args.dim,
        matched.len(),
        start.elapsed().as_secs_f64()
    );

    if args.reduce == 0 {
        return Ok(());
    }
    let references = ReferenceSet {
        scenes: vec!["street".into()],
        cameras: vec![MapCamera {
            model: "PINHOLE".into(),
            width: WIDTH,
            height: HEIGHT,
            params: params.to_vec(),
        }],
        images,
        model_points: 0,
    };
    let features = FeatureSet {
        dim: args.dim,
        global_dim: args.global_dim,
        images: features,
    };
    let extractor = ExtractorSettings::new(
        args.model.clone(),
        None,
        (640, 480),
        (640, 480),
        DetectorConfig::default(),
    );
    let triangulation = TriangulationParams::default();
    let settings = ReduceSettings {
        extractor: &extractor,
        triangulation: &triangulation,
        pair_matching: PairMatching::Epipolar,
        assemble: AssembleSettings {
            encoding: DescriptorEncoding::F16,
            max_pca_dim: 256,
            stand_in_cos: DEFAULT_STAND_IN_COS,
        },
        out: Some(&args.out),
        threads: args.threads,
    };
    let pool = thread_pool(args.threads)?;
    let t_reduce = Instant::now();
    let report = reduce_stage(
        &settings,
        &references,
        &features,
        "synthetic",
        &matched,
        StageSeconds::default(),
        &pool,
        t_reduce,
    )?;
    println!(
        "reduce: {} tracks, {} points in {:.1} s (tracks {:.1} s, triangulation {:.1} s, writing {:.1} s)",
        report.tracks,
        report.points,
        t_reduce.elapsed().as_secs_f64(),
        report.seconds.tracks,
        report.seconds.triangulation,
        report.seconds.writing
    );
    Ok(())
}
