//! `deploy/slurm/build.sbatch` end to end: a single-node Slurm (controller and node
//! daemon on this machine, started and stopped here) runs a 4-shard NAIP plan as a job
//! array, and its catalog equals the one of the same shards built by hand.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::shards::{self, catalog};
use crate::util::{self, Env};

/// A throwaway Slurm cluster under `dir` (`scripts/slurm-local.sh`), stopped on drop, so a
/// failed assertion leaves no daemon behind.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let c = Cluster {
            dir: dir.to_path_buf(),
            conf: dir.join("etc/slurm.conf"),
        };
        let out = Command::new("bash")
            .arg(script())
            .args(["start".as_ref(), dir.as_os_str()])
            // A finished job is purged after 4 s, so `sbatch --wait` sees it end soon.
            .env("SLURM_LOCAL_EXTRA_CONF", "MinJobAge=4")
            .output()
            .expect("run scripts/slurm-local.sh");
        assert!(
            out.status.success(),
            "the single-node Slurm did not start (set-up installs slurm-wlm and munge): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        c
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(script())
            .args(["stop".as_ref(), self.dir.as_os_str()])
            .status();
    }
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm-local.sh")
}

/// The catalog's figures that say what it holds: its digest, each shard's digest and
/// tile count, the owned total.
fn summary(c: &serde_json::Value) -> Vec<String> {
    let mut s = vec![c["digest"].to_string(), c["tiles"].to_string()];
    for sh in c["shards"].as_array().unwrap() {
        s.push(format!("{} {} {}", sh["index"], sh["digest"], sh["tiles"]));
    }
    s
}

#[test]
fn a_slurm_job_array_builds_the_shards_a_hand_build_does() {
    let env = Env::new();
    let toy = util::toy();
    let plan = env.path("plan.json");
    let mut a = vec!["plan".to_string()];
    a.extend(shards::plan_args(toy.manifest.to_str().unwrap(), &plan));
    env.ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&plan).unwrap()).unwrap();
    let n = p["shards"].as_array().unwrap().len();
    assert_eq!(n, 4, "the plan cuts the scene into 2 x 2 shards");

    // One directory per run under the target, short enough for munge's socket path; the
    // script stops daemons an earlier, killed run left there.
    let cluster = Cluster::start(&Path::new(env!("CARGO_TARGET_TMPDIR")).join("slurm"));
    let by_slurm = env.path("slurm");
    let out = Command::new("sbatch")
        .args([
            "--wait",
            &format!("--array=0-{}", n - 1),
            "--cpus-per-task=1",
        ])
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/slurm/build.sbatch"))
        .env("SLURM_CONF", &cluster.conf)
        .env("PLAN", &plan)
        .env("OUT", &by_slurm)
        .env("SKYFIX", env!("CARGO_BIN_EXE_skyfix"))
        .current_dir(env.dir.path())
        .output()
        .expect("run sbatch");
    let logs: String = std::fs::read_dir(env.dir.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".out"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap_or_default())
        .collect();
    assert!(
        out.status.success(),
        "sbatch --wait: {}\n{}\ntask logs:\n{logs}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    drop(cluster);
    assert_eq!(logs.matches("skyfix-build: shard").count(), n, "{logs}");

    let by_hand = env.path("hand");
    std::fs::create_dir_all(&by_hand).unwrap();
    let (pl, mut built) = (plan.to_str().unwrap(), (vec![], vec![]));
    for k in 0..n {
        let db = by_hand.join(format!("{k}.sqlite"));
        let (kk, d) = (k.to_string(), db.to_str().unwrap().to_string());
        env.ok(&["build", "--plan", pl, "--shard", &kk, "--db", &d, "-q"]);
        built.0.push(by_slurm.join(format!("{k}.sqlite")));
        built.1.push(db);
    }
    let slurm = catalog(&env, &env.path("slurm.catalog"), &built.0);
    let hand = catalog(&env, &env.path("hand.catalog"), &built.1);
    assert_eq!(summary(&slurm), summary(&hand), "{slurm}\n{hand}");
    assert!(slurm["tiles"].as_u64().unwrap() > 0, "{slurm}");
}
