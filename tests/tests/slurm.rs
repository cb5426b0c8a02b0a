//! The sharded build under a real Slurm: `tools/cluster/local_slurm.sh` starts a one-node
//! cluster from Debian's slurm-wlm and munge (`tools/setup.sh --tests` installs them),
//! `tools/cluster/submit.sh` submits the plan's four stages as dependent jobs (two of them
//! arrays), and the map it writes is the one-process build's, byte for byte, and localizes
//! every query of the bundled scene near its ground truth.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

use hfloc_e2e::{
    HEIGHT, MAX_KEYPOINTS, WIDTH, binary, ground_truth, model, queries, read_poses, root, run,
    scene, scene_map,
};

/// Stops the cluster it started when dropped, also when the test fails.
struct Cluster {
    state: PathBuf,
    port: String,
}

impl Cluster {
    fn start(state: &Path) -> Cluster {
        // Two test processes on one machine (two worktrees) each get their own ports.
        let port = (20_000 + 2 * (std::process::id() % 4_000)).to_string();
        let cluster = Cluster {
            state: state.to_path_buf(),
            port,
        };
        let output = cluster.script("start");
        assert!(
            output.status.success(),
            "local_slurm.sh start failed:\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        cluster
    }

    fn script(&self, command: &str) -> std::process::Output {
        Command::new("bash")
            .arg(root().join("tools/cluster/local_slurm.sh"))
            .arg(command)
            .arg(&self.state)
            .env("HFLOC_SLURM_PORT", &self.port)
            .output()
            .unwrap()
    }

    fn conf(&self) -> PathBuf {
        self.state.join("slurm.conf")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.script("stop");
    }
}

fn slurm_installed() -> bool {
    Command::new("bash")
        .args(["-c", "command -v slurmctld slurmd sbatch squeue munged"])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Every job log of the run, for a failure message.
fn job_logs(run: &Path) -> String {
    let mut text = String::new();
    if let Ok(entries) = std::fs::read_dir(run.join("logs")) {
        for entry in entries.flatten() {
            let body = std::fs::read_to_string(entry.path()).unwrap_or_default();
            text += &format!("--- {}\n{body}\n", entry.path().display());
        }
    }
    text
}

#[test]
fn slurm_jobs_build_the_one_process_map_and_it_localizes_every_query() {
    if !slurm_installed() {
        eprintln!(
            "skipping: slurmctld, slurmd, sbatch or munged not found (bash tools/setup.sh --tests \
             installs Debian's slurm-wlm and munge)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("slurm"));
    let (run_dir, map) = (dir.path().join("run"), dir.path().join("fountain.hfmap"));

    let output = Command::new("bash")
        .current_dir(root())
        .arg(root().join("tools/cluster/submit.sh"))
        .args(["--wait", "--run"])
        .arg(&run_dir)
        .args(["--extract-shards", "3", "--match-shards", "2", "--"])
        .args([OsStr::new("--dataset"), scene().as_os_str()])
        .args([OsStr::new("--model"), model().as_os_str()])
        .args(["--width", WIDTH, "--height", HEIGHT])
        .args(["--max-keypoints", MAX_KEYPOINTS, "--no-progress", "--out"])
        .arg(&map)
        .env("SLURM_CONF", cluster.conf())
        .env("HFMAP", binary("hfmap"))
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "submit.sh failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stderr),
        job_logs(&run_dir)
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    for job in ["hfmap-extract", "hfmap-pairs", "hfmap-match"] {
        assert!(stderr.contains(&format!("{job} ")), "{stderr}");
    }
    assert!(!stderr.contains("FAILED"), "{stderr}");
    let logs = job_logs(&run_dir);
    for shard in ["extract shard 2/3", "match shard 1/2"] {
        assert!(logs.contains(shard), "no task ran {shard}:\n{logs}");
    }

    // The same map as `hfmap build` with the same options.
    hfloc_map::Map::open(&map).unwrap();
    assert!(
        std::fs::read(&map).unwrap() == std::fs::read(&scene_map().path).unwrap(),
        "the Slurm-built map differs from the one-process map"
    );

    let poses = dir.path().join("poses.txt");
    let mut args = vec![
        "localize".into(),
        "--map".into(),
        map.into_os_string(),
        "--model".into(),
        model().into_os_string(),
        "--images".into(),
        scene().join("images").into_os_string(),
        "--list".into(),
        scene().join("queries.txt").into_os_string(),
        "--camera".into(),
        scene().join("cameras.txt").into_os_string(),
        "--out".into(),
    ];
    args.push(poses.clone().into_os_string());
    run("hfloc", args).expect_code(0);
    let poses = read_poses(&poses);
    assert_eq!(
        poses.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>(),
        queries()
    );
    for (name, pose) in &poses {
        let truth = ground_truth(name);
        let (position, rotation) = (pose.position_error(&truth), pose.rotation_error_deg(&truth));
        assert!(
            position <= 0.5 && rotation <= 5.0,
            "{name}: {position:.3} m, {rotation:.2} deg off the ground truth"
        );
    }
}
