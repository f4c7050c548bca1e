//! The plan of the shipped experiments: `table1.toml` has the paper's 600 runs, one dataset per task
//! (none where D4RL's file is present), one offline stage per task × seed × offline job shared by the
//! methods that start from it, and stages sorted by level with dependencies on earlier levels; bad
//! experiment files exit 2 naming the key.

use std::collections::BTreeMap;
use std::path::Path;

use relce_gpu::experiment::{self, SweepPlan};

use super::shipped;
use crate::runs::{assert_exit, bin, scratch, stderr};

/// `experiments/<name>.toml` with its runs and data directory moved into `dir` (so that no dataset
/// of this checkout is found, and nothing is planned under it), its other paths made absolute.
fn moved(dir: &Path, name: &str) -> std::path::PathBuf {
    let text = std::fs::read_to_string(shipped("experiments").join(format!("{name}.toml"))).expect("shipped");
    let text = text.replacen(
        "[experiment]\n",
        &format!("[experiment]\npipelines = {:?}\ndata_dir = {:?}\n", shipped("configs"), dir.join("data")),
        1,
    );
    let text = text
        .lines()
        .map(|l| match l.split(' ').next() {
            Some("runs_root") => format!("runs_root = {:?}", dir.join("runs")),
            Some("rates") => {
                let name = l.split('"').nth(1).expect("rates = \"FILE\"");
                format!("rates = {:?}", shipped("experiments").join(name))
            }
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::create_dir_all(dir.join("data")).expect("data dir");
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).expect("should write the experiment");
    path
}

fn plan_of(file: &Path) -> SweepPlan {
    experiment::plan(&experiment::read(file).expect("the experiment should read")).expect("it should plan")
}

/// How many stages of each kind.
fn kinds(plan: &SweepPlan) -> BTreeMap<&'static str, usize> {
    let mut counts = BTreeMap::new();
    for s in &plan.stages {
        *counts.entry(s.kind).or_default() += 1;
    }
    counts
}

#[test]
fn table1_plans_the_papers_runs_and_shares_stages() {
    let dir = scratch("sweep-plan-table1");
    let plan = plan_of(&moved(&dir, "table1"));
    assert_eq!(plan.runs.len(), 6 * 10 * 10);
    // Datasets: one per task; offline: COMBO, TD3+BC and IQL per task × seed; online: one per run.
    assert_eq!(kinds(&plan), BTreeMap::from([("dataset", 10), ("offline", 300), ("online", 600)]));
    let users =
        |i: usize| plan.runs.iter().filter(|r| r.stages.contains(&i)).map(|r| r.method.as_str()).collect::<Vec<_>>();
    for s in &plan.stages {
        match (s.kind, s.algo.as_str()) {
            // Every method with an offline stage (four of six) on each of 10 seeds.
            ("dataset", _) => assert_eq!(users(s.index).len(), 40, "{s:?}"),
            ("offline", "combo") => assert_eq!(users(s.index), ["relce", "residual-rnn-sac"], "{s:?}"),
            ("offline", "td3bc") => assert_eq!(users(s.index), ["adaptive-bc"]),
            ("offline", "iql") => assert_eq!(users(s.index), ["pex"]),
            ("online", _) => assert_eq!(users(s.index).len(), 1),
            other => panic!("unexpected stage {other:?}"),
        }
        assert!(s.deps.iter().all(|&d| plan.stages[d].level < s.level), "{s:?} depends on a later level");
        assert!(!s.done);
    }
    assert!(plan.stages.windows(2).all(|w| w[0].level <= w[1].level), "stages sorted by level");
    assert!(plan.stages.iter().enumerate().all(|(i, s)| s.index == i));
    for run in &plan.runs {
        let online = &plan.stages[run.online];
        assert_eq!(online.algo, run.method);
        assert!(online.dir.starts_with(dir.join("runs").join(&run.task).join(format!("s{}", run.seed))));
        let expected = if ["rnn-sac", "pearl"].contains(&run.method.as_str()) { 1 } else { 3 };
        assert_eq!(run.stages.len(), expected, "{run:?}");
        // The chain: dataset → offline of this seed → online.
        for pair in run.stages.windows(2) {
            assert_eq!(plan.stages[pair[1]].deps, [pair[0]]);
        }
    }
    assert_eq!(plan.levels().iter().map(Vec::len).collect::<Vec<_>>(), [10, 300, 600]);
}

#[test]
fn a_dataset_file_present_is_used_and_a_finished_stage_is_counted() {
    let dir = scratch("sweep-plan-found");
    let file = moved(&dir, "table1");
    std::fs::write(dir.join("data").join("hopper-medium-replay.hdf5"), b"").expect("a dataset file");
    let plan = plan_of(&file);
    assert_eq!(kinds(&plan)["dataset"], 9);
    let dataset = plan.stages.iter().find(|s| s.kind == "dataset").expect("a dataset stage");
    std::fs::create_dir_all(&dataset.dir).expect("stage dir");
    std::fs::write(dataset.dir.join("stage.json"), "{}").expect("marker");
    let again = plan_of(&file);
    assert_eq!(again.stages.iter().filter(|s| s.done).count(), 1);
    let out = bin().args(["sweep", "plan"]).arg(&file).output().expect("should start relce-gpu");
    assert_exit(&out, 0);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("600 runs") && text.contains("909 stages, 1 finished already"), "{text}");
    // The cost model covers every stage of table1 (experiments/rates-cpu.toml).
    assert!(text.contains("estimated cost, from") && !text.contains("without rates"), "{text}");
}

#[test]
fn the_shipped_experiments_plan() {
    let dir = scratch("sweep-plan-shipped");
    let pendulum = plan_of(&moved(&dir, "pendulum"));
    assert_eq!(pendulum.runs.len(), 18);
    assert_eq!(kinds(&pendulum), BTreeMap::from([("dataset", 1), ("offline", 9), ("online", 18)]));
    let ood = plan_of(&moved(&dir, "ood-hopper"));
    assert_eq!(ood.runs.len(), 20);
    assert_eq!(kinds(&ood), BTreeMap::from([("dataset", 1), ("offline", 20), ("online", 20), ("ood", 20)]));
    for run in &ood.runs {
        let last = &ood.stages[*run.stages.last().expect("stages")];
        assert_eq!((last.kind, last.deps.as_slice()), ("ood", [run.online].as_slice()));
    }
}

#[test]
fn bad_experiment_files_exit_2_naming_the_key() {
    let dir = scratch("sweep-plan-bad");
    let good = std::fs::read_to_string(moved(&dir, "pendulum")).expect("written");
    let cases = [
        ("method", good.replace("\"pearl\"]", "\"dreamer\"]"), "experiment.methods"),
        ("seeds", good.replace("seeds = [0, 1, 2]", "seeds = []"), "experiment.seeds"),
        ("twice", good.replace("seeds = [0, 1, 2]", "seeds = [0, 1, 1]"), "listed twice"),
        ("task", good.replace("tasks = [\"invertedpendulum-replay\"]", "tasks = [\"pong\"]"), "no pipeline file"),
        ("job", good.replace("relce = [", "relcee = ["), "set.relcee"),
        ("key", good.replace("[experiment]\n", "[experiment]\nseed = 3\n"), "seed"),
        ("override", good.replace("\"online.total_steps=20000\"", "\"online.total_step=20000\""), "total_step"),
    ];
    for (name, text, expected) in cases {
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, text).expect("should write");
        let out = bin().args(["sweep", "plan"]).arg(&file).output().expect("should start relce-gpu");
        assert_exit(&out, 2);
        assert!(stderr(&out).contains(expected), "{name}: {}", stderr(&out));
    }
    assert!(!dir.join("runs").exists(), "planning writes nothing");
}
