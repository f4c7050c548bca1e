//! Config fuzz (issue 23, "checks that stay"): every numeric field of every shipped config set to
//! 0, −1, NaN, ±inf and 1e30 must give exit 0 or 2 from `config check`, and a value `config check`
//! accepts must give exit 0 or 2 from the job's start too: never a panic, a divergence or another
//! code. `config check` runs in this process (`cli::run_from`: thousands of cases in about a second);
//! each accepted case then starts its job as a process with tiny budgets (pipeline files excepted:
//! they would run every stage).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use relce_gpu::algo::adaptive_bc::offline::Td3BcRunConfig;
use relce_gpu::algo::adaptive_bc::online::AdaptiveBcConfig;
use relce_gpu::algo::collect::CollectConfig;
use relce_gpu::algo::combo::offline::OfflineConfig;
use relce_gpu::algo::pearl::online::PearlConfig;
use relce_gpu::algo::pex::offline::IqlOfflineConfig;
use relce_gpu::algo::pex::online::PexConfig;
use relce_gpu::algo::relce::RelceConfig;
use relce_gpu::algo::rnn_sac::online::{ResidualRnnSacConfig, RnnSacJobConfig};
use relce_gpu::run::config::{ConfigSource, resolve};
use relce_gpu::toy::ToyConfig;
use serde_json::Value;

use super::{bin, scratch, stderr};

/// The values every numeric field is set to (TOML).
const VALUES: [&str; 6] = ["0", "-1", "nan", "inf", "-inf", "1e30"];

/// Overrides that make each job stop almost at once (a few steps, layers of width 8); the fuzzed
/// value comes after them and wins. `{data}` and `{offline}` are filled in per run.
fn tiny(algo: &str) -> Vec<String> {
    let list: &[&str] = match algo {
        "toy" => &["toy.steps=20", "toy.eval_interval=10"],
        "collect" => &[
            "collect.datasets=[\"medium\"]",
            "collect.train_steps=300",
            "collect.warmup_steps=100",
            "collect.transitions=200",
            "collect.eval_interval=300",
            "collect.eval_episodes=1",
            "collect.rollout_envs=2",
            "sac.hidden=[8]",
            "sac.batch=16",
            "sac.buffer_capacity=1000",
        ],
        "combo" => &[
            "run.data_dir=\"{data}\"",
            "dynamics.members=2",
            "dynamics.elites=1",
            "dynamics.hidden=[8]",
            "dynamics.weight_decays=[0.0001, 0.0001]",
            "dynamics.max_epochs=1",
            "dynamics.batch=32",
            "combo.hidden=[8]",
            "combo.batch=16",
            "combo.num_repeat_actions=2",
            "train.epochs=1",
            "train.steps_per_epoch=5",
            "train.eval_episodes=1",
            "train.rollout_freq=5",
            "train.rollout_batch=10",
            "train.rollout_length=1",
            "train.model_retain_epochs=1",
        ],
        "relce" => &[
            "offline.run_dir=\"{offline}\"",
            "encoder.batch=8",
            "encoder.token_width=4",
            "encoder.decoder_hidden=[8]",
            "residual.hidden=[8]",
            "online.total_steps=60",
            "online.warmup_episodes=1",
            "online.eval_every=60",
            "online.eval_episodes=1",
            "online.buffer_episodes=10",
        ],
        "td3bc" => &[
            "run.data_dir=\"{data}\"",
            "td3bc.hidden=[8]",
            "td3bc.ensemble=2",
            "td3bc.batch=16",
            "train.steps=5",
            "train.eval_every=5",
            "train.eval_episodes=1",
        ],
        "iql" => &[
            "run.data_dir=\"{data}\"",
            "iql.hidden=[8]",
            "iql.batch=16",
            "train.steps=5",
            "train.eval_every=5",
            "train.eval_episodes=1",
        ],
        "adaptive-bc" => &[
            "offline.run_dir=\"{td3bc}\"",
            "online.total_steps=60",
            "online.eval_every=60",
            "online.eval_episodes=1",
            "adaptive_bc.utd=1",
            "adaptive_bc.seed_min=100",
            "adaptive_bc.buffer_capacity=1000",
        ],
        "pex" => &[
            "offline.run_dir=\"{iql}\"",
            "online.total_steps=60",
            "online.eval_every=60",
            "online.eval_episodes=1",
            "pex.initial_steps=20",
            "pex.buffer_capacity=1000",
        ],
        "rnn-sac" => &[
            "online.total_steps=60",
            "online.eval_every=60",
            "online.eval_episodes=1",
            "rnn_sac.gru_hidden=8",
            "rnn_sac.hidden=[8]",
            "rnn_sac.seq_len=4",
            "rnn_sac.batch=2",
            "rnn_sac.initial_episodes=1",
            "rnn_sac.buffer_capacity=1000",
        ],
        "residual-rnn-sac" => &[
            "offline.run_dir=\"{offline}\"",
            "online.total_steps=60",
            "online.eval_every=60",
            "online.eval_episodes=1",
            "rnn_sac.gru_hidden=8",
            "rnn_sac.hidden=[8]",
            "rnn_sac.seq_len=4",
            "rnn_sac.batch=2",
            "rnn_sac.initial_episodes=1",
            "rnn_sac.buffer_capacity=1000",
        ],
        "pearl" => &[
            "online.total_steps=60",
            "online.eval_every=60",
            "online.eval_episodes=1",
            "pearl.initial_steps=20",
            "pearl.hidden=[8]",
            "pearl.encoder_hidden=[8]",
            "pearl.meta_batch=2",
            "pearl.batch=8",
            "pearl.context_batch=4",
        ],
        _ => &[],
    };
    list.iter().map(|s| s.to_string()).collect()
}

/// One case: a config, the tiny overrides, and one numeric field set to one value.
struct Case {
    file: PathBuf,
    algo: String,
    env: String,
    set: Vec<String>,
}

impl Case {
    fn fuzzed(&self) -> &str {
        self.set.last().expect("a case ends with its fuzzed value")
    }
}

/// The configs of the online stages the pipeline builds from the job's defaults when their section
/// names no file (no relce or adaptive-bc config is shipped as a file).
const DEFAULTS: [(&str, &str); 2] = [
    ("relce", "[run]\ntask = \"hopper-medium\"\nalgo = \"relce\"\n\n[offline]\nrun_dir = \"runs/combo\"\n"),
    ("adaptive-bc", "[run]\ntask = \"hopper-medium\"\nalgo = \"adaptive-bc\"\n\n[offline]\nrun_dir = \"runs/td3bc\"\n"),
];

fn shipped_configs(dir: &Path) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut files = Vec::new();
    let mut dirs = vec![root];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "toml") {
                files.push(p);
            }
        }
    }
    files.sort();
    for (algo, text) in DEFAULTS {
        let file = dir.join(format!("{algo}-defaults.toml"));
        std::fs::write(&file, text).unwrap();
        files.push(file);
    }
    files
}

/// The resolved config (shipped file plus the tiny overrides) as JSON.
fn resolved(file: &Path, algo: &str, set: &[String]) -> Value {
    let mut src = ConfigSource::read(file).unwrap();
    let args = relce_gpu::cli::run::OverrideArgs { set: set.to_vec(), ..Default::default() };
    src.overrides = args.overrides().unwrap();
    let json = |v: Result<Value, serde_json::Error>| v.unwrap();
    match algo {
        "toy" => json(serde_json::to_value(resolve::<ToyConfig>(&src).unwrap())),
        "collect" => json(serde_json::to_value(resolve::<CollectConfig>(&src).unwrap())),
        "combo" => json(serde_json::to_value(resolve::<OfflineConfig>(&src).unwrap())),
        "relce" => json(serde_json::to_value(resolve::<RelceConfig>(&src).unwrap())),
        "td3bc" => json(serde_json::to_value(resolve::<Td3BcRunConfig>(&src).unwrap())),
        "adaptive-bc" => json(serde_json::to_value(resolve::<AdaptiveBcConfig>(&src).unwrap())),
        "iql" => json(serde_json::to_value(resolve::<IqlOfflineConfig>(&src).unwrap())),
        "pex" => json(serde_json::to_value(resolve::<PexConfig>(&src).unwrap())),
        "pearl" => json(serde_json::to_value(resolve::<PearlConfig>(&src).unwrap())),
        "rnn-sac" => json(serde_json::to_value(resolve::<RnnSacJobConfig>(&src).unwrap())),
        "residual-rnn-sac" => json(serde_json::to_value(resolve::<ResidualRnnSacConfig>(&src).unwrap())),
        // The pipeline file: its own numbers, as written.
        _ => serde_json::to_value(toml::from_str::<toml::Table>(&src.text).unwrap()).unwrap(),
    }
}

/// Every numeric leaf of `value` as (dotted key, TOML of the leaf set to each of [`VALUES`]); an array
/// of numbers is fuzzed in its first element, the others kept.
fn numeric_fields(value: &Value, prefix: &str, out: &mut Vec<(String, Vec<String>)>) {
    let Value::Object(map) = value else { return };
    for (k, v) in map {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            Value::Number(_) => out.push((key, VALUES.iter().map(|x| x.to_string()).collect())),
            Value::Array(items) if items.first().is_some_and(Value::is_number) => {
                let rest: Vec<String> = items[1..].iter().map(|x| x.to_string()).collect();
                let arrays =
                    VALUES.iter().map(|x| format!("[{}]", [vec![x.to_string()], rest.clone()].concat().join(", ")));
                out.push((key, arrays.collect()));
            }
            Value::Object(_) => numeric_fields(v, &key, out),
            _ => {}
        }
    }
}

/// `config check` in this process: its exit code, or the panic's message.
fn config_check(case: &Case) -> Result<u8, String> {
    let mut args = vec!["relce-gpu".to_string(), "config".into(), "check".into(), case.file.display().to_string()];
    for s in &case.set {
        args.push("--set".into());
        args.push(s.clone());
    }
    let run = std::panic::catch_unwind(|| relce_gpu::cli::run_from(&args));
    match run {
        Ok(Ok(code)) if code == ExitCode::SUCCESS => Ok(0),
        Ok(Ok(code)) => Err(format!("{code:?}")),
        Ok(Err(e)) => Ok(relce_gpu::cli::exit_code_for(&e)),
        Err(panic) => Err(panic.downcast_ref::<String>().cloned().unwrap_or_else(|| "a panic".into())),
    }
}

/// The command that runs a config of `algo`.
fn command(algo: &str) -> &'static str {
    match algo {
        "combo" => "offline",
        "collect" => "collect",
        "relce" => "relce",
        "td3bc" => "td3bc",
        "adaptive-bc" => "adaptive-bc",
        "iql" => "iql",
        "pex" => "pex",
        "pearl" => "pearl",
        "rnn-sac" => "rnn-sac",
        "residual-rnn-sac" => "residual-rnn-sac",
        _ => "toy",
    }
}

#[test]
fn every_numeric_field_of_every_shipped_config_gives_exit_0_or_2_from_check_and_job_start() {
    let dir = scratch("fuzz");
    let data = dir.join("data");
    let offline = dir.join("offline");
    let (td3bc, iql) = (dir.join("td3bc"), dir.join("iql"));
    let fill = |s: &str| {
        let s = s.replace("{data}", &data.display().to_string()).replace("{offline}", &offline.display().to_string());
        s.replace("{td3bc}", &td3bc.display().to_string()).replace("{iql}", &iql.display().to_string())
    };

    let mut cases = Vec::new();
    for file in shipped_configs(&dir) {
        let text = std::fs::read_to_string(&file).unwrap();
        let table: toml::Table = toml::from_str(&text).unwrap();
        let algo = table["run"]["algo"].as_str().unwrap().to_string();
        let env =
            table.get("dataset").and_then(|d| d.get("env")).and_then(|e| e.as_str()).unwrap_or("hopper").to_string();
        let mut set: Vec<String> = tiny(&algo).iter().map(|s| fill(s)).collect();
        if ["combo", "td3bc", "iql"].contains(&algo.as_str()) {
            set.push(format!("dataset.files=[\"{env}-random.hdf5\"]"));
        }
        let mut fields = Vec::new();
        numeric_fields(&resolved(&file, &algo, &set), "", &mut fields);
        for (key, values) in fields {
            for v in values {
                let mut set = set.clone();
                set.push(format!("{key}={v}"));
                cases.push(Case { file: file.clone(), algo: algo.clone(), env: env.clone(), set });
            }
        }
    }

    let started = std::time::Instant::now();
    let mut bad = Vec::new();
    let mut accepted = Vec::new();
    let total = cases.len();
    for case in cases {
        match config_check(&case) {
            Ok(0) => accepted.push(case),
            Ok(2) => {}
            Ok(code) => bad.push(format!("config check {} --set {}: exit {code}", case.file.display(), case.fuzzed())),
            Err(panic) => bad.push(format!("config check {} --set {}: {panic}", case.file.display(), case.fuzzed())),
        }
    }
    let n_accepted = accepted.len();
    // Pipeline files start every stage with full budgets: their cases are checked only.
    let chosen: Vec<Case> = accepted.into_iter().filter(|c| c.algo != "train").collect();
    let checked = started.elapsed();

    // What the offline and relce starts read: one small random dataset per environment, one offline run.
    let offline_jobs = ["combo", "td3bc", "iql"];
    let mut envs: Vec<&str> =
        chosen.iter().filter(|c| offline_jobs.contains(&c.algo.as_str())).map(|c| c.env.as_str()).collect();
    envs.push("hopper");
    envs.sort();
    envs.dedup();
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    for env in envs {
        let out = bin()
            .arg("collect")
            .arg("--config")
            .arg(configs.join(format!("collect/{env}.toml")))
            .args(["--device", "cpu", "--set", "collect.datasets=[\"random\"]", "--set", "collect.transitions=300"])
            .arg("--set")
            .arg(format!("run.data_dir=\"{}\"", data.display()))
            .arg("--run-dir")
            .arg(dir.join(format!("collect-{env}")))
            .output()
            .unwrap();
        super::assert_exit(&out, 0);
    }
    // One tiny hopper run of each offline job, for the online jobs' starts.
    for (algo, config, run_dir) in [
        ("combo", "offline/hopper-medium.toml", &offline),
        ("td3bc", "td3bc/hopper-medium.toml", &td3bc),
        ("iql", "iql/hopper-medium.toml", &iql),
    ] {
        let mut cmd = bin();
        cmd.arg(command(algo)).arg("--config").arg(configs.join(config)).args(["--device", "cpu", "--run-dir"]);
        cmd.arg(run_dir);
        for s in tiny(algo).iter().map(|s| fill(s)).chain(["dataset.files=[\"hopper-random.hdf5\"]".to_string()]) {
            cmd.arg("--set").arg(s);
        }
        super::assert_exit(&cmd.output().unwrap(), 0);
    }

    for (i, case) in chosen.iter().enumerate() {
        let mut cmd = bin();
        cmd.arg(command(&case.algo)).arg("--config").arg(&case.file).args(["--device", "cpu", "--run-dir"]);
        cmd.arg(dir.join(format!("job-{i}")));
        for s in &case.set {
            cmd.arg("--set").arg(s);
        }
        let out = cmd.output().unwrap();
        if !matches!(out.status.code(), Some(0 | 2)) {
            let err = stderr(&out);
            let tail: String = err.lines().rev().take(3).collect::<Vec<_>>().join(" | ");
            bad.push(format!(
                "{} {} --set {}: exit {:?}: {tail}",
                command(&case.algo),
                case.file.display(),
                case.fuzzed(),
                out.status.code()
            ));
        }
    }
    eprintln!(
        "{total} cases, {n_accepted} accepted by config check ({:.1} s), {} job starts ({:.1} s)",
        checked.as_secs_f64(),
        chosen.len(),
        (started.elapsed() - checked).as_secs_f64()
    );
    assert!(bad.is_empty(), "{} of the cases broke:\n{}", bad.len(), bad.join("\n"));
}
