//! `relce-gpu train` end to end on tiny budgets, from the shipped InvertedPendulum collect and
//! COMBO configs: every stage runs and writes its artifacts (on the software adapter); an unchanged
//! pipeline reuses every stage without touching it, and a changed override re-runs that stage and
//! the ones below it in new directories; `--stage` runs one stage and refuses one whose inputs are
//! missing; a dataset file already present is used as it is; bad pipeline files exit 2 before any
//! stage runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::SystemTime;

use relce_gpu::run::dir::LOCK_FILE;

use crate::runs::{assert_exit, bin, scratch, stderr};

/// The shipped base configs the tiny pipelines start from.
fn shipped(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(path)
}

/// A tiny pipeline: what varies between the tests' pipeline files.
struct Tiny {
    device: &'static str,
    /// `[dataset].files` (looked for in `<dir>/data`).
    files: Vec<String>,
    /// Gradient steps per COMBO epoch (one epoch).
    offline_steps: u64,
    /// ReLCE's online steps.
    relce_steps: u64,
    /// Lines added to the file's end (e.g. a bad key).
    extra: String,
}

impl Default for Tiny {
    fn default() -> Self {
        Self { device: "cpu", files: Vec::new(), offline_steps: 50, relce_steps: 300, extra: String::new() }
    }
}

/// Writes `<dir>/pipeline.toml`: run directory `<dir>/pipe`, data directory `<dir>/data`; a
/// 600-step SAC replay dataset (hidden [16, 16]), one COMBO epoch (dynamics [16, 16], 2 epochs;
/// COMBO [16, 16]), ReLCE with a small encoder and residual (hidden 16), two-episode evaluations
/// every 150 steps.
fn write_pipeline(dir: &Path, t: &Tiny) -> PathBuf {
    let list = |items: &[String]| items.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ");
    let text = format!(
        "[run]\ntask = \"invertedpendulum-replay\"\nalgo = \"train\"\nseed = 1\ndevice = \"{device}\"\n\
         data_dir = {data:?}\nrun_dir = {pipe:?}\n\n\
         [dataset]\nenv = \"invertedpendulum\"\nkind = \"replay\"\nfiles = [{files}]\nconfig = {collect:?}\nset = [\n\
         \"collect.train_steps=600\", \"collect.warmup_steps=300\", \"collect.eval_interval=300\",\n\
         \"collect.eval_episodes=1\", \"collect.rollout_envs=2\", \"sac.hidden=[16, 16]\", \"sac.batch=32\",\n\
         \"run.checkpoint_interval=300\", \"run.log_interval=100\",\n]\n\n\
         [combo]\nconfig = {offline:?}\nset = [\n\
         \"dynamics.hidden=[16, 16]\", \"dynamics.weight_decays=[2.5e-5, 5e-5, 1e-4]\", \"dynamics.max_epochs=2\",\n\
         \"combo.hidden=[16, 16]\", \"combo.num_repeat_actions=2\", \"train.epochs=1\",\n\
         \"train.steps_per_epoch={offline_steps}\", \"train.rollout_freq=50\", \"train.rollout_batch=200\",\n\
         \"train.eval_episodes=1\", \"run.checkpoint_interval=50\", \"run.log_interval=25\",\n]\n\n\
         [relce]\nset = [\n\
         \"encoder.context=3\", \"encoder.horizon=2\", \"encoder.kernels=[2, 1]\", \"encoder.batch=16\",\n\
         \"encoder.token_width=4\", \"encoder.latent_dim=4\", \"encoder.decoder_hidden=[16]\", \"residual.hidden=[16, 16]\",\n\
         \"online.total_steps={relce_steps}\", \"online.warmup_episodes=1\", \"online.eval_every=150\",\n\
         \"online.eval_episodes=2\", \"run.checkpoint_interval=150\", \"run.log_interval=50\",\n]\n{extra}\n",
        device = t.device,
        data = dir.join("data"),
        pipe = dir.join("pipe"),
        files = list(&t.files),
        collect = shipped("collect/invertedpendulum.toml"),
        offline = shipped("offline/invertedpendulum-replay.toml"),
        offline_steps = t.offline_steps,
        relce_steps = t.relce_steps,
        extra = t.extra,
    );
    let path = dir.join("pipeline.toml");
    std::fs::write(&path, text).expect("should write the pipeline file");
    path
}

fn train(pipeline: &Path, extra: &[&str]) -> Output {
    bin().arg("train").arg("--config").arg(pipeline).args(extra).output().expect("should start relce-gpu")
}

/// One entry of `stages.json`, read as plain JSON (not through the crate's own type).
#[derive(Debug, Clone, PartialEq)]
struct Record {
    stage: String,
    method: String,
    algo: String,
    dir: PathBuf,
    hash: String,
    status: String,
    artifacts: Vec<PathBuf>,
}

fn stages(root: &Path) -> Vec<Record> {
    let path = root.join("stages.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let json: serde_json::Value = serde_json::from_str(&text).expect("stages.json should be JSON");
    let str_of = |v: &serde_json::Value, key: &str| {
        v[key].as_str().unwrap_or_else(|| panic!("stages.json: `{key}` is not a string in {v}")).to_string()
    };
    json.as_array()
        .expect("stages.json should be a list")
        .iter()
        .map(|v| Record {
            stage: str_of(v, "stage"),
            method: str_of(v, "method"),
            algo: str_of(v, "algo"),
            dir: PathBuf::from(str_of(v, "dir")),
            hash: str_of(v, "hash"),
            status: str_of(v, "status"),
            artifacts: v["artifacts"]
                .as_array()
                .expect("artifacts should be a list")
                .iter()
                .map(|a| PathBuf::from(a.as_str().expect("an artifact path")))
                .collect(),
        })
        .collect()
}

/// The stages' names and statuses, in order.
fn statuses(records: &[Record]) -> Vec<(&str, &str)> {
    records.iter().map(|r| (r.stage.as_str(), r.status.as_str())).collect()
}

fn stage<'a>(records: &'a [Record], name: &str) -> &'a Record {
    records.iter().find(|r| r.stage == name).unwrap_or_else(|| panic!("no stage `{name}` in {records:?}"))
}

/// Every file under `dir` (recursively) with its modification time and bytes; every directory
/// with `None`. Lock files are left out: each `train` rewrites its holder's pid there.
type Snapshot = BTreeMap<PathBuf, Option<(SystemTime, Vec<u8>)>>;

fn snapshot(dir: &Path) -> Snapshot {
    let mut out = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())).flatten() {
            let path = e.path();
            if e.file_name() == LOCK_FILE {
                continue;
            }
            if path.is_dir() {
                out.insert(path.clone(), None);
                todo.push(path);
            } else {
                let modified = e.metadata().and_then(|m| m.modified()).expect("an mtime");
                out.insert(path.clone(), Some((modified, std::fs::read(&path).expect("should read"))));
            }
        }
    }
    out
}

/// Asserts `dir` holds exactly the files and directories of `before`, every file unmodified.
fn assert_untouched(dir: &Path, before: &Snapshot, what: &str) {
    let after = snapshot(dir);
    let names = |m: &Snapshot| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&after), names(before), "{what}: {} holds other entries", dir.display());
    for (path, file) in before {
        assert!(&after[path] == file, "{what}: {} was rewritten", path.display());
    }
}

/// The names of the entries of `dir`, sorted.
fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// A stage directory is `<pipeline dir>/<job>-<16 hex digits of its hash>` (the dataset's: `dataset-…`).
fn assert_stage_dir(root: &Path, r: &Record) {
    assert_eq!(r.hash.len(), 16, "{r:?}");
    assert!(r.hash.chars().all(|c| c.is_ascii_hexdigit()), "{r:?}");
    let prefix = if r.stage == "dataset" { "dataset" } else { &r.algo };
    assert_eq!(r.dir, root.join(format!("{prefix}-{}", r.hash)), "{r:?}");
}

#[test]
fn the_tiny_quickstart_runs_every_stage_on_the_software_adapter_and_writes_every_artifact() {
    let dir = scratch("pipeline-software");
    let file = write_pipeline(&dir, &Tiny { device: "software", ..Tiny::default() });
    let out = train(&file, &[]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    let root = dir.join("pipe");
    let records = stages(&root);
    assert_eq!(statuses(&records), [("dataset", "ran"), ("offline", "ran"), ("online", "ran")], "{err}");
    for r in &records {
        assert_stage_dir(&root, r);
        for f in ["config.toml", "stage.json", "eval.csv"] {
            assert!(r.dir.join(f).is_file(), "stage {}: {f} missing; it holds {:?}", r.stage, entries(&r.dir));
        }
        for a in &r.artifacts {
            assert!(a.exists(), "stage {}: artifact {} missing", r.stage, a.display());
        }
        let config = std::fs::read_to_string(r.dir.join("config.toml")).unwrap();
        assert!(config.contains("device = \"software\""), "stage {}: the pipeline's device:\n{config}", r.stage);
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(r.dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["system"]["backend"], "wgpu", "stage {}: ran on {}", r.stage, meta["system"]);
    }
    let (dataset, offline, relce) = (stage(&records, "dataset"), stage(&records, "offline"), stage(&records, "online"));
    let hdf5 = dataset.dir.join("invertedpendulum-replay.hdf5");
    assert!(hdf5.is_file(), "the dataset stage's file: it holds {:?}", entries(&dataset.dir));
    assert_eq!(dataset.artifacts, std::slice::from_ref(&hdf5));
    // Each stage reads the one above it.
    let offline_config = std::fs::read_to_string(offline.dir.join("config.toml")).unwrap();
    assert!(offline_config.contains(&format!("{:?}", hdf5.display().to_string())), "{offline_config}");
    let relce_config = std::fs::read_to_string(relce.dir.join("config.toml")).unwrap();
    assert!(relce_config.contains(&format!("{:?}", offline.dir.display().to_string())), "{relce_config}");
    for f in ["learning_curve.svg", "learning_curve.png"] {
        assert!(relce.dir.join(f).is_file(), "{f} missing from the relce stage");
        assert!(relce.artifacts.contains(&relce.dir.join(f)), "{f} not listed in {:?}", relce.artifacts);
    }
    for label in ["offline policy (COMBO)", "ReLCE"] {
        let line = err.lines().find(|l| l.trim_start().starts_with(label));
        let line = line.unwrap_or_else(|| panic!("no `{label}` line in the score table:\n{err}"));
        assert!(line.contains('±') && line.contains("episodes"), "{line}");
    }
    assert!(err.contains("ReLCE") && !err.contains("not evaluated"), "{err}");
    let evaluations: Vec<u64> = std::fs::read_to_string(relce.dir.join("eval.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .filter(|&s| s > 0)
        .collect();
    // The list under its heading (one line here: fewer than ten evaluations).
    let curve = err.lines().skip_while(|l| !l.contains("ReLCE at each evaluation")).nth(1);
    let curve = curve.unwrap_or_else(|| panic!("no evaluation list:\n{err}"));
    let step = |p: &str| -> u64 {
        let p = p.trim().split(' ').next().unwrap();
        p.strip_suffix('k').map_or_else(|| p.parse().unwrap(), |k| k.parse::<u64>().unwrap() * 1000)
    };
    let listed: Vec<u64> = curve.split(", ").map(step).collect();
    let mut expected = evaluations;
    expected.dedup();
    assert_eq!(listed, expected, "every evaluation after step 0 in step order: {curve}");

    // The evaluation artifacts, on the same adapter, through the pipeline directory.
    for extra in [&["--sweep", "mass", "--episodes", "1"][..], &["--predict"][..]] {
        let out = bin().arg("eval").arg("--run").arg(&root).args(extra).output().unwrap();
        assert_exit(&out, 0);
    }
    for f in ["ood_mass.csv", "ood_mass.svg", "ood_mass.png", "predictions.csv"]
        .into_iter()
        .chain(["predictions.svg", "predictions.png"])
    {
        assert!(relce.dir.join(f).is_file(), "{f} missing from the relce stage: {:?}", entries(&relce.dir));
    }
}

#[test]
fn an_unchanged_pipeline_reuses_every_stage_and_a_changed_override_reruns_its_stage_and_those_below() {
    let dir = scratch("pipeline-reuse");
    let root = dir.join("pipe");
    let file = write_pipeline(&dir, &Tiny::default());
    assert_exit(&train(&file, &[]), 0);
    let first = stages(&root);
    assert_eq!(statuses(&first), [("dataset", "ran"), ("offline", "ran"), ("online", "ran")]);
    let relce = stage(&first, "online").dir.clone();
    let ckpts = entries(&relce.join("ckpt"));
    assert!(!ckpts.is_empty(), "the relce stage has checkpoints");
    let before: Vec<_> = first.iter().map(|r| snapshot(&r.dir)).collect();

    // Unchanged: every stage reused, no file of theirs rewritten, the same directories listed.
    let out = train(&file, &[]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    for r in &first {
        let line = format!("stage {} ({}): config unchanged, reusing {}", r.stage, r.algo, r.dir.display());
        assert!(err.contains(&line), "no `{line}` in:\n{err}");
    }
    assert!(!err.contains(": running in") && !err.contains(": resuming in"), "{err}");
    assert!(err.contains("offline policy (COMBO)"), "the score table, also on reuse:\n{err}");
    let second = stages(&root);
    assert_eq!(statuses(&second), [("dataset", "reused"), ("offline", "reused"), ("online", "reused")]);
    for (a, b) in first.iter().zip(&second) {
        assert_eq!((&a.dir, &a.hash, &a.artifacts), (&b.dir, &b.hash, &b.artifacts), "stage {}", a.stage);
    }
    for (r, snap) in first.iter().zip(&before) {
        assert_untouched(&r.dir, snap, &format!("reused stage {}", r.stage));
    }
    assert_eq!(entries(&relce.join("ckpt")), ckpts);

    // A ReLCE override changed: only ReLCE runs, in a new directory; the old one is left as it was.
    let file = write_pipeline(&dir, &Tiny { relce_steps: 200, ..Tiny::default() });
    assert_exit(&train(&file, &[]), 0);
    let third = stages(&root);
    assert_eq!(statuses(&third), [("dataset", "reused"), ("offline", "reused"), ("online", "ran")]);
    assert_eq!(stage(&third, "offline").dir, stage(&first, "offline").dir);
    let new_relce = stage(&third, "online");
    assert_stage_dir(&root, new_relce);
    assert_ne!(new_relce.hash, stage(&first, "online").hash);
    assert!(new_relce.dir.join("stage.json").is_file());
    let config = std::fs::read_to_string(new_relce.dir.join("config.toml")).unwrap();
    assert!(config.contains("total_steps = 200"), "{config}");
    for (r, snap) in first.iter().zip(&before) {
        assert_untouched(&r.dir, snap, &format!("stage {} after a relce change", r.stage));
    }

    // An offline override changed: COMBO and ReLCE run in new directories, the dataset is reused.
    let file = write_pipeline(&dir, &Tiny { relce_steps: 200, offline_steps: 40, ..Tiny::default() });
    assert_exit(&train(&file, &[]), 0);
    let fourth = stages(&root);
    assert_eq!(statuses(&fourth), [("dataset", "reused"), ("offline", "ran"), ("online", "ran")]);
    assert_eq!(stage(&fourth, "dataset").dir, stage(&first, "dataset").dir);
    let (offline, relce) = (stage(&fourth, "offline"), stage(&fourth, "online"));
    assert_ne!(offline.hash, stage(&first, "offline").hash);
    // Same ReLCE overrides as the third run, but a new offline run under it: a new hash.
    assert!(![&first, &third].iter().any(|rs| stage(rs, "online").hash == relce.hash), "{relce:?}");
    let config = std::fs::read_to_string(relce.dir.join("config.toml")).unwrap();
    assert!(config.contains(&format!("{:?}", offline.dir.display().to_string())), "{config}");
    for (r, snap) in first.iter().zip(&before) {
        assert_untouched(&r.dir, snap, &format!("stage {} after an offline change", r.stage));
    }
    let dirs =
        entries(&root).into_iter().filter(|n| !n.ends_with(".toml") && !n.ends_with(".json") && n != LOCK_FILE).count();
    assert_eq!(dirs, 1 + 2 + 3, "one dataset, two offline, three relce stage directories: {:?}", entries(&root));
}

#[test]
fn stage_runs_one_stage_and_refuses_one_whose_input_stage_has_not_finished() {
    let dir = scratch("pipeline-stage");
    let root = dir.join("pipe");
    let file = write_pipeline(&dir, &Tiny::default());
    let out = train(&file, &["--stage", "dataset"]);
    assert_exit(&out, 0);
    let records = stages(&root);
    assert_eq!(statuses(&records), [("dataset", "ran"), ("offline", "pending"), ("online", "pending")]);
    assert!(stage(&records, "dataset").dir.join("stage.json").is_file());
    for name in ["offline", "online"] {
        assert!(!stage(&records, name).dir.exists(), "stage {name} should not have started");
    }
    assert!(!stderr(&out).contains("offline policy (COMBO)"), "no score table without ReLCE:\n{}", stderr(&out));

    let listing = snapshot(&root);
    let out = train(&file, &["--stage", "online"]);
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("stage `offline` has not finished") && err.contains("--stage offline"), "{err}");
    assert_untouched(&root, &listing, "a refused --stage online");
}

#[test]
fn a_dataset_file_in_the_data_dir_is_used_and_nothing_is_collected() {
    let dir = scratch("pipeline-found");
    super::offline::dataset(&dir);
    let found = dir.join("data/invertedpendulum-random.hdf5");
    assert!(found.is_file());
    let files = vec!["missing-v2.hdf5".to_string(), "invertedpendulum-random.hdf5".to_string()];
    let file = write_pipeline(&dir, &Tiny { files, ..Tiny::default() });
    let out = train(&file, &["--stage", "offline"]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    assert!(err.contains(&format!("stage dataset: using {}", found.display())), "{err}");
    let root = dir.join("pipe");
    let records = stages(&root);
    assert_eq!(statuses(&records), [("dataset", "found"), ("offline", "ran"), ("online", "pending")]);
    assert_eq!(stage(&records, "dataset").artifacts, std::slice::from_ref(&found));
    assert!(!entries(&root).iter().any(|n| n.starts_with("dataset-")), "collect ran: {:?}", entries(&root));
    let config = std::fs::read_to_string(stage(&records, "offline").dir.join("config.toml")).unwrap();
    assert!(config.contains(&format!("{:?}", found.display().to_string())), "COMBO reads the found file:\n{config}");
}

#[test]
fn bad_pipeline_files_exit_2_naming_the_file_and_key_before_any_stage_runs() {
    let dir = scratch("pipeline-bad");
    let root = dir.join("pipe");
    let good = write_pipeline(&dir, &Tiny::default());
    assert_exit(&train(&good, &["--stage", "dataset"]), 0);
    let text = std::fs::read_to_string(&good).unwrap();
    let listing = snapshot(&root);
    // A relative stage config is looked for beside the pipeline file.
    let missing = dir.join("no-such-offline.toml").display().to_string();

    let cases: [(&str, String, &[&str]); 7] = [
        ("algo", text.replace("algo = \"train\"", "algo = \"combo\""), &["run.algo", "combo"]),
        (
            "method",
            text.replace("algo = \"train\"", "algo = \"train\"\nmethod = \"dreamer\""),
            &["run.method", "dreamer", "relce"],
        ),
        (
            "missing-config",
            text.replace(&format!("{:?}", shipped("offline/invertedpendulum-replay.toml")), "\"no-such-offline.toml\""),
            &["combo.config", &missing],
        ),
        (
            "malformed-set",
            text.replace("\"online.eval_every=150\"", "\"online.eval_every\""),
            &["relce.set", "online.eval_every"],
        ),
        (
            "unknown-key",
            text.replace("\"online.eval_every=150\"", "\"online.eval_evry=150\""),
            &["relce.set", "online.eval_evry"],
        ),
        ("unknown-pipeline-key", text.replace("[relce]\n", "[relce]\nsteps = 3\n"), &["relce.steps"]),
        (
            "stage-seed",
            text.replace("\"online.eval_every=150\"", "\"run.seed=7\""),
            &["relce.set", "run.seed", "pipeline's [run]"],
        ),
    ];
    for (name, bad, words) in cases {
        assert_ne!(bad, text, "case {name} should change the file");
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, bad).unwrap();
        let out = train(&file, &[]);
        assert_exit(&out, 2);
        let err = stderr(&out);
        assert!(err.contains(&file.display().to_string()), "case {name}: the file is named:\n{err}");
        for w in words {
            assert!(err.contains(w), "case {name}: `{w}` is named:\n{err}");
        }
        assert_untouched(&root, &listing, &format!("case {name}"));
    }
}

/// ReLCE's labels in the score table.
fn relce_labels() -> relce_gpu::report::Labels {
    relce_gpu::report::Labels::of("relce").expect("relce is an online job")
}

/// The score table of a hand-written `eval.csv`: the offline policy at step 0 and ReLCE at its last
/// evaluation, by mass ratio (two values); no damping block (one value); every evaluation listed.
#[test]
fn score_table_breaks_the_scores_down_by_mass_ratio() {
    let dir = scratch("score-table");
    let rows = [
        "0,0,100,100,10,0.25,1,",
        "0,1,50,50,5,1,1,",
        "0,2,70,70,7,1,1,",
        "5000,0,1000,1000,100,0.25,1,",
        "5000,1,1000,1000,100,1,1,",
        "5000,2,1000,1000,100,1,1,",
        "10000,0,200,200,20,0.25,1,",
        "10000,1,1000,1000,100,1,1,",
        "10000,2,800,800,80,1,1,",
    ];
    let header = "step,episode,return,length,normalized,mass_ratio,damping_ratio,seed";
    std::fs::write(dir.join("eval.csv"), format!("{header}\n{}\n", rows.join("\n"))).unwrap();
    let table = relce_gpu::report::score_table(&dir, "random", &relce_labels()).unwrap();
    let lines: Vec<&str> = table.lines().map(str::trim).collect();
    let after = |label: &str| lines.iter().position(|l| l.starts_with(label)).unwrap_or_else(|| panic!("{table}"));
    let words = |i: usize| lines[i].split_whitespace().collect::<Vec<_>>();
    assert_eq!(words(after("offline policy"))[3..6], ["7.3", "±", "2.5"], "{table}");
    assert_eq!(words(after("ReLCE "))[1..4], ["66.7", "±", "41.6"], "{table}");
    let block = after("by mass ratio");
    assert_eq!(words(block + 1), ["×0.25", "10.0", "20.0", "1"], "{table}");
    assert_eq!(words(block + 2), ["×1", "6.0", "90.0", "2"], "{table}");
    assert!(!table.contains("by damping ratio"), "{table}");
    assert_eq!(lines[after("ReLCE at each evaluation") + 1], "5k 100.0, 10k 66.7", "{table}");
    assert!(!table.contains("best evaluation"), "no best/ yet:\n{table}");

    // With the state of the 5k evaluation kept in best/, the table names it.
    let offsets = relce_gpu::run::log::LogOffsets { progress: 0, metrics: 0, eval: 0, events: None };
    let snapshot = relce_gpu::run::checkpoint::Snapshot::new(&()).unwrap();
    relce_gpu::run::checkpoint::write(&dir.join("best"), 5000, Some(100.0), &offsets, &snapshot, false, None).unwrap();
    let table = relce_gpu::report::score_table(&dir, "random", &relce_labels()).unwrap();
    let lines: Vec<&str> = table.lines().map(str::trim).collect();
    let best = lines.iter().position(|l| l.starts_with("ReLCE, best evaluation")).unwrap_or_else(|| panic!("{table}"));
    assert_eq!(lines[best].split_whitespace().collect::<Vec<_>>()[3..9], ["100.0", "±", "0.0", "(step", "5000,", "3"]);
    assert!(lines[best + 1].contains("--checkpoint best"), "{table}");
}

#[test]
fn a_second_train_on_a_pipeline_dir_in_use_exits_2_naming_the_holder() {
    let dir = scratch("pipeline-lock");
    let root = dir.join("pipe");
    let file = write_pipeline(&dir, &Tiny::default());
    // Another `train` holds the pipeline directory (here: this test, with the same lock).
    std::fs::create_dir_all(&root).unwrap();
    let lock = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(root.join(LOCK_FILE)).unwrap();
    lock.try_lock().unwrap();
    std::fs::write(root.join(LOCK_FILE), "pid 4242 on host elsewhere\n").unwrap();
    let listing = snapshot(&root);
    let out = train(&file, &["--stage", "dataset"]);
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("in use by pid 4242 on host elsewhere") && err.contains(&root.display().to_string()), "{err}");
    assert_untouched(&root, &listing, "a refused train");
    assert_eq!(std::fs::read_to_string(root.join(LOCK_FILE)).unwrap(), "pid 4242 on host elsewhere\n");
}

#[test]
fn a_signal_in_a_stage_exits_3_and_the_same_train_command_continues_it() {
    let dir = scratch("pipeline-stop");
    super::offline::dataset(&dir);
    let files = vec!["invertedpendulum-random.hdf5".to_string()];
    let file = write_pipeline(&dir, &Tiny { files, ..Tiny::default() });
    let mut cmd = bin();
    cmd.arg("train").arg("--config").arg(&file).args(["--stage", "offline"]);
    // The offline job's first phase that checks for signals: its dataset load, else dynamics training.
    let stop = super::stops::Job::spawn(cmd).term_on("stage offline (combo): running");
    assert_eq!(stop.code, Some(3), "{}", stop.stderr);
    assert!(stop.latency < std::time::Duration::from_secs(5), "stopped after {:?}", stop.latency);
    assert!(stop.stderr.contains("stage offline stopped: run the same `relce-gpu train` command"), "{}", stop.stderr);
    eprintln!("stop latency in train's offline stage: {:.0} ms", stop.latency.as_secs_f64() * 1e3);
    let out = train(&file, &["--stage", "offline"]);
    assert_exit(&out, 0);
    assert_eq!(statuses(&stages(&dir.join("pipe")))[1], ("offline", "ran"));
}

/// The baselines' stages at tiny budgets, appended to the tiny pipeline.
const TINY_BASELINES: &str = "\
[td3bc]\nset = [\"td3bc.hidden=[16, 16]\", \"td3bc.ensemble=2\", \"td3bc.batch=32\", \"train.steps=20\", \"train.eval_every=20\",
\"train.eval_episodes=1\", \"run.checkpoint_interval=20\"]\n\n\
[adaptive-bc]\nset = [\"online.total_steps=150\", \"online.eval_every=150\", \"online.eval_episodes=1\", \"adaptive_bc.utd=2\",
\"adaptive_bc.seed_min=100\", \"adaptive_bc.buffer_capacity=1000\", \"run.checkpoint_interval=150\"]\n\n\
[iql]\nset = [\"iql.hidden=[16, 16]\", \"iql.batch=32\", \"train.steps=20\", \"train.eval_every=20\", \"train.eval_episodes=1\",
\"run.checkpoint_interval=20\"]\n\n\
[pex]\nset = [\"online.total_steps=150\", \"online.eval_every=150\", \"online.eval_episodes=1\", \"pex.initial_steps=50\",
\"pex.buffer_capacity=1000\", \"run.checkpoint_interval=150\"]\n";

/// `train --method` runs Adaptive BC and PEX (on the software adapter) in one pipeline directory: the
/// dataset stage is shared, `stages.json` lists both methods' stages, and `eval` finds each method's run.
#[test]
fn the_baselines_run_on_the_software_adapter_sharing_the_dataset_stage_and_eval_finds_each() {
    let dir = scratch("pipeline-methods");
    let root = dir.join("pipe");
    let file = write_pipeline(&dir, &Tiny { device: "software", extra: TINY_BASELINES.into(), ..Tiny::default() });
    let out = train(&file, &["--method", "adaptive-bc"]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    assert!(err.contains("offline policy (TD3+BC)") && err.contains("Adaptive BC"), "the score table:\n{err}");
    let dataset = stage(&stages(&root), "dataset").dir.clone();

    let out = train(&file, &["--method", "pex"]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    let reused = format!("stage dataset (collect): config unchanged, reusing {}", dataset.display());
    assert!(err.contains(&reused), "the dataset stage is shared:\n{err}");
    assert!(err.contains("offline policy (IQL)") && err.contains("PEX"), "the score table:\n{err}");
    let records = stages(&root);
    let listed: Vec<(&str, &str, &str)> =
        records.iter().map(|r| (r.stage.as_str(), r.method.as_str(), r.algo.as_str())).collect();
    assert_eq!(
        listed,
        [
            ("dataset", "pex", "collect"),
            ("offline", "adaptive-bc", "td3bc"),
            ("online", "adaptive-bc", "adaptive-bc"),
            ("offline", "pex", "iql"),
            ("online", "pex", "pex"),
        ]
    );
    for r in &records {
        assert_stage_dir(&root, r);
        assert!(r.dir.join("stage.json").is_file(), "{r:?}");
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(r.dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["system"]["backend"], "wgpu", "stage {}: ran on {}", r.stage, meta["system"]);
    }

    // Two methods finished here: eval asks which, and evaluates either.
    let out = bin().arg("eval").arg("--run").arg(&root).output().unwrap();
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("--method") && stderr(&out).contains("adaptive-bc, pex"), "{}", stderr(&out));
    let out = bin().arg("eval").arg("--run").arg(&root).args(["--method", "pex"]).output().unwrap();
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("offline policy (IQL)"), "{}", stderr(&out));
    let online = records.iter().find(|r| r.method == "adaptive-bc" && r.stage == "online").unwrap();
    let out = bin()
        .arg("eval")
        .arg("--run")
        .arg(&root)
        .args(["--method", "adaptive-bc", "--episodes", "1"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    let csv = std::fs::read_to_string(online.dir.join("perturbed.csv")).unwrap();
    assert!(
        csv.lines().any(|l| l.starts_with("adaptive-bc,")) && csv.lines().any(|l| l.starts_with("offline,")),
        "{csv}"
    );

    let out = train(&file, &["--method", "dreamer"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("dreamer") && stderr(&out).contains("relce, adaptive-bc, pex"), "{}", stderr(&out));
}

/// Tiny recurrent and meta-RL stages: RNN SAC and PEARL from scratch, Residual RNN SAC on COMBO's run.
const TINY_RECURRENT: &str = "\n\
[rnn-sac]\nset = [\"online.total_steps=120\", \"online.eval_every=120\", \"online.eval_episodes=1\", \"rnn_sac.gru_hidden=8\",\n\
\"rnn_sac.hidden=[16, 16]\", \"rnn_sac.seq_len=8\", \"rnn_sac.batch=4\", \"rnn_sac.initial_episodes=1\", \"run.checkpoint_interval=120\"]\n\n\
[residual-rnn-sac]\nset = [\"online.total_steps=120\", \"online.eval_every=120\", \"online.eval_episodes=1\", \"rnn_sac.gru_hidden=8\",\n\
\"rnn_sac.hidden=[16, 16]\", \"rnn_sac.seq_len=8\", \"rnn_sac.batch=4\", \"rnn_sac.initial_episodes=1\", \"run.checkpoint_interval=120\"]\n\n\
[pearl]\nset = [\"online.total_steps=120\", \"online.eval_every=120\", \"online.eval_episodes=1\", \"pearl.hidden=[16, 16]\",\n\
\"pearl.encoder_hidden=[16]\", \"pearl.batch=8\", \"pearl.context_batch=4\", \"pearl.meta_batch=2\", \"pearl.initial_steps=40\",\n\
\"run.checkpoint_interval=120\"]\n";

/// `train --method` runs the methods trained from scratch online (RNN SAC, PEARL) as their online stage
/// alone (no dataset or offline stage, refused as `--stage`), and Residual RNN SAC on the COMBO stage
/// ReLCE's method ran; `eval` evaluates a from-scratch method's policy alone.
#[test]
fn rnn_sac_and_pearl_run_online_alone_and_residual_rnn_sac_reuses_relces_combo_stage() {
    let dir = scratch("pipeline-recurrent");
    let root = dir.join("pipe");
    let file = write_pipeline(&dir, &Tiny { extra: TINY_RECURRENT.into(), relce_steps: 150, ..Tiny::default() });
    let out = train(&file, &["--method", "rnn-sac", "--stage", "offline"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("only stage is `online`"), "{}", stderr(&out));
    assert!(!root.join("stages.json").exists(), "a refused train writes nothing");

    for method in ["rnn-sac", "pearl"] {
        let out = train(&file, &["--method", method]);
        assert_exit(&out, 0);
        let err = stderr(&out);
        assert!(err.contains("untrained policy (step 0)"), "the score table:\n{err}");
        assert!(
            !err.contains("stage dataset") && !err.contains("stage offline"),
            "{method} has no such stages:\n{err}"
        );
    }
    let out = train(&file, &["--method", "relce"]);
    assert_exit(&out, 0);
    let combo = stage(&stages(&root), "offline").dir.clone();
    let out = train(&file, &["--method", "residual-rnn-sac"]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    let reused = format!("stage offline (combo): config unchanged, reusing {}", combo.display());
    assert!(err.contains(&reused), "Residual RNN SAC starts from ReLCE's COMBO run:\n{err}");
    assert!(err.contains("offline policy (COMBO)") && err.contains("Residual RNN SAC"), "the score table:\n{err}");
    let records = stages(&root);
    let listed: Vec<(&str, &str, &str)> =
        records.iter().map(|r| (r.stage.as_str(), r.method.as_str(), r.algo.as_str())).collect();
    assert_eq!(
        listed,
        [
            ("dataset", "residual-rnn-sac", "collect"),
            ("online", "rnn-sac", "rnn-sac"),
            ("online", "pearl", "pearl"),
            ("offline", "relce", "combo"),
            ("online", "relce", "relce"),
            ("offline", "residual-rnn-sac", "combo"),
            ("online", "residual-rnn-sac", "residual-rnn-sac"),
        ]
    );
    for r in &records {
        assert_stage_dir(&root, r);
    }
    let rnn = records.iter().find(|r| r.method == "rnn-sac").unwrap();
    let curve = std::fs::read_to_string(rnn.dir.join("learning_curve.svg")).unwrap();
    assert!(curve.contains("untrained policy (step 0)") && !curve.contains("offline"), "the step-0 line's label");

    // A from-scratch method's run has no offline policy: eval evaluates the method's alone.
    let pearl = records.iter().find(|r| r.method == "pearl").unwrap();
    let out = bin().arg("eval").arg("--run").arg(&pearl.dir).args(["--episodes", "1"]).output().unwrap();
    assert_exit(&out, 0);
    let csv = std::fs::read_to_string(pearl.dir.join("perturbed.csv")).unwrap();
    assert!(csv.lines().skip(1).all(|l| l.starts_with("pearl,")), "{csv}");
}

#[test]
fn train_with_seeds_runs_each_seeds_pipeline_as_that_seed_alone() {
    let dir = scratch("pipeline-seeds");
    let pipeline = write_pipeline(&dir, &Tiny { relce_steps: 200, ..Tiny::default() });
    let out = train(&pipeline, &["--seeds", "1..3"]);
    assert_exit(&out, 0);
    let alone = dir.join("alone");
    assert_exit(&train(&pipeline, &["--seed", "2", "--run-dir", alone.to_str().unwrap()]), 0);
    let (group, single) = (stages(&dir.join("pipe/s2")), stages(&alone));
    assert_eq!(statuses(&group), vec![("dataset", "ran"), ("offline", "ran"), ("online", "ran")]);
    assert_eq!(stages(&dir.join("pipe/s1")).len(), 3, "seed 1's pipeline ran too");
    for (g, a) in group.iter().zip(&single) {
        // (The stage configs name paths in their own pipeline directory, so their hashes differ.)
        assert_eq!(g.stage, a.stage);
        super::group::assert_same_run(&a.dir, &g.dir);
    }
    // Seeds that share one dataset (`[dataset] seed`, as sweeps set it): it is collected once.
    let shared = dir.join("shared");
    let set = ["dataset.seed=7".to_string(), format!("dataset.root={:?}", shared.to_str().unwrap())];
    let out = train(&pipeline, &["--seeds", "3,4", "--set", &set[0], "--set", &set[1]]);
    assert_exit(&out, 0);
    let datasets: Vec<PathBuf> =
        ["s3", "s4"].iter().map(|s| stage(&stages(&dir.join("pipe").join(s)), "dataset").dir.clone()).collect();
    assert_eq!(datasets[0], datasets[1]);
    assert_eq!(entries(&shared).iter().filter(|e| !e.ends_with(".toml")).count(), 1, "{:?}", entries(&shared));
}
