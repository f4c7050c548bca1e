//! The Slurm executor (`sweep slurm`, issue 26) without Slurm: the batch script `experiment::slurm`
//! writes, run by bash with a stand-in relce-gpu and `scontrol`, so its signal forwarding, exit
//! codes and self-requeue are the ones a cluster sees. (scripts/slurm-check runs it on a real Slurm.)

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use relce_gpu::experiment::{
    self,
    slurm::{self, SlurmOptions},
};

use crate::runs::{assert_exit, bin, scratch, stderr};

/// A stand-in for relce-gpu: `--log-path` prints `<dir>/logs/stage-I.log` (a directory that does
/// not exist yet, as a stage's parent before its first run); the task prints its thread
/// count, marks itself ready and then ends as `FAKE_TASK` says: `wait` (until USR1 or SIGTERM, then
/// exit 3, as a stopped stage does) or an exit code.
const FAKE_RELCE: &str = r#"#!/bin/bash
if [ "${6:-}" = --log-path ]; then echo "$FAKE_DIR/logs/stage-$5.log"; exit 0; fi
echo "task $5 starts with RAYON_NUM_THREADS=$RAYON_NUM_THREADS"
if [ "$FAKE_TASK" != wait ]; then echo "task exits $FAKE_TASK"; exit "$FAKE_TASK"; fi
sleep 30 & sleeper=$!
trap 'echo "task got USR1"; kill $sleeper; exit 3' USR1
trap 'echo "task got TERM"; kill $sleeper; exit 3' TERM
touch "$FAKE_DIR/ready"
wait
"#;

/// A stand-in for scontrol: records its arguments.
const FAKE_SCONTROL: &str = "#!/bin/bash\necho \"$@\" >> \"$FAKE_DIR/scontrol.calls\"\n";

fn executable(path: &Path, text: &str) {
    std::fs::write(path, text).expect("should write a stand-in");
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).expect("should make it executable");
}

/// An experiment of one run (RNN SAC, trained from scratch, so its one stage is the online one,
/// index 0) with its runs under `<dir>/runs`.
fn experiment(dir: &Path) -> PathBuf {
    let file = dir.join("one.toml");
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let text = format!(
        "[experiment]\nmethods = [\"rnn-sac\"]\ntasks = [\"invertedpendulum-replay\"]\nseeds = [0]\n\
         pipelines = {configs:?}\nruns_root = {runs:?}\n\n[resources]\ncpus_per_job = 2\ntime = \"00:10:00\"\nmem = \"1G\"\n",
        runs = dir.join("runs"),
    );
    std::fs::write(&file, text).expect("should write the experiment");
    file
}

/// The batch script of that experiment's one stage, written with the stand-in relce-gpu.
fn batch_script(dir: &Path) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    executable(&bin.join("relce-gpu"), FAKE_RELCE);
    executable(&bin.join("scontrol"), FAKE_SCONTROL);
    let exp = experiment::read(&experiment(dir)).expect("the experiment should read");
    let plan = experiment::plan(&exp).expect("the experiment should plan");
    let scripts = slurm::scripts(&exp, &plan, &SlurmOptions::default(), &bin.join("relce-gpu"), dir).unwrap();
    assert_eq!(scripts.iter().map(|s| s.stages.clone()).collect::<Vec<_>>(), [vec![0]]);
    let path = dir.join("online.sbatch");
    std::fs::write(&path, &scripts[0].text).unwrap();
    path
}

/// Starts the batch script as Slurm would for array task 0 of job 77.
fn start(dir: &Path, script: &Path, fake_task: &str) -> Child {
    let path = format!("{}:{}", dir.join("bin").display(), std::env::var("PATH").unwrap_or_default());
    Command::new("bash")
        .arg(script)
        .env("PATH", path)
        .env("FAKE_DIR", dir)
        .env("FAKE_TASK", fake_task)
        .env("SLURM_ARRAY_TASK_ID", "0")
        .env("SLURM_ARRAY_JOB_ID", "77")
        .env("SLURM_CPUS_PER_TASK", "2")
        .stdout(std::fs::File::create(dir.join("slurm.out")).unwrap())
        .spawn()
        .expect("should start bash")
}

fn wait_ready(dir: &Path) {
    let start = Instant::now();
    while !dir.join("ready").exists() {
        assert!(start.elapsed() < Duration::from_secs(5), "the stand-in task did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill").arg(format!("-{sig}")).arg(child.id().to_string()).status().unwrap();
    assert!(ok.success());
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

#[test]
fn usr1_is_forwarded_and_the_stopped_task_requeues_itself() {
    let dir = scratch("slurm-usr1");
    let script = batch_script(&dir);
    let mut child = start(&dir, &script, "wait");
    wait_ready(&dir);
    signal(&child, "USR1");
    let status = child.wait().unwrap();
    assert_eq!(
        status.code(),
        Some(3),
        "the script exits with the task's code; output:\n{}",
        read(&dir.join("slurm.out"))
    );
    let log = read(&dir.join("logs/stage-0.log"));
    assert!(log.contains("RAYON_NUM_THREADS=2") && log.contains("task got USR1"), "task log:\n{log}");
    assert_eq!(read(&dir.join("scontrol.calls")), "requeue 77_0\n");
}

#[test]
fn sigterm_is_forwarded_but_slurm_does_the_requeue() {
    let dir = scratch("slurm-term");
    let script = batch_script(&dir);
    let mut child = start(&dir, &script, "wait");
    wait_ready(&dir);
    signal(&child, "TERM");
    assert_eq!(child.wait().unwrap().code(), Some(3));
    assert!(read(&dir.join("logs/stage-0.log")).contains("task got TERM"));
    assert!(
        !dir.join("scontrol.calls").exists(),
        "after SIGTERM (requeue, preemption or scancel) the script must not requeue"
    );
}

#[test]
fn a_finished_or_refused_task_passes_its_exit_code_on_without_requeue() {
    for code in [0, 2, 4] {
        let dir = scratch("slurm-exit");
        let script = batch_script(&dir);
        let status = start(&dir, &script, &code.to_string()).wait().unwrap();
        assert_eq!(status.code(), Some(code));
        assert!(read(&dir.join("logs/stage-0.log")).contains(&format!("task exits {code}")));
        assert!(read(&dir.join("slurm.out")).contains("starts stage 0"), "the start line goes to Slurm's output");
        assert!(!dir.join("scontrol.calls").exists());
    }
}

#[test]
fn dry_run_writes_the_scripts_and_submits_nothing() {
    let dir = scratch("slurm-dry");
    let file = experiment(&dir);
    // No sbatch on PATH: a dry run must not need it.
    let out = bin().args(["sweep", "slurm"]).arg(&file).arg("--dry-run").env("PATH", "/nonexistent").output().unwrap();
    assert_exit(&out, 0);
    let script = dir.join("runs/slurm/2-online.sbatch");
    let text = std::fs::read_to_string(&script).expect("the online level's script");
    assert!(text.contains("#SBATCH --array=0\n") && text.contains("#SBATCH --job-name=one-online\n"), "{text}");
    let relce = format!("relce='{}'", env!("CARGO_BIN_EXE_relce-gpu"));
    assert!(text.contains(&relce), "the script runs this binary: {text}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("nothing submitted"));
}

#[test]
fn without_sbatch_the_submission_is_refused_with_exit_2() {
    let dir = scratch("slurm-nosbatch");
    let file = experiment(&dir);
    let out = bin().args(["sweep", "slurm"]).arg(&file).env("PATH", "/nonexistent").output().unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("sbatch not found") && err.contains("relce-gpu sweep run"), "{err}");
}

#[test]
fn a_bad_time_limit_is_refused_with_exit_2() {
    let dir = scratch("slurm-badtime");
    let file = experiment(&dir);
    let out = bin().args(["sweep", "slurm"]).arg(&file).args(["--time", "soon", "--dry-run"]).output().unwrap();
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("time limit `soon`"), "{}", stderr(&out));
    assert!(!dir.join("runs/slurm").exists(), "nothing is written for a refused submission");
}
