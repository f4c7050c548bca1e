//! `relce-gpu sweep slurm`: the Slurm executor. It writes one sbatch job array per stage level of a
//! sweep's plan (`<runs_root>/slurm/<level>-<kind>.sbatch`), holding that level's unfinished stages,
//! one array task per stage (the array task id is the stage's index in the plan), and submits them
//! in level order, each level after the previous one has ended. Each task runs `relce-gpu sweep task
//! EXP --index $SLURM_ARRAY_TASK_ID`, appending to the stage's log (`<run dir>.log`, what `sweep
//! status` reads for both executors), so a task resolves its run from the plan, not from the script.
//!
//! Preemption: the jobs ask for `--requeue` and `--signal=B:USR1@GRACE_S`; the batch script forwards
//! USR1 and SIGTERM to the task, which checkpoints and exits 3. After USR1 (Slurm's warning before
//! the time limit) the script requeues its own array task, which then resumes from the checkpoint.
//! After SIGTERM it does not: Slurm sends SIGTERM when it requeues a job itself (`scontrol requeue`,
//! preemption in requeue mode), and when a user cancels one, and requeueing a cancelled job that is
//! still completing puts it back in the queue (measured on Slurm 22.05), so `scancel` would not stop
//! a sweep. A requeued or duplicated task never writes into a run another process holds: the stage's
//! job holds its run directory's lock and a second one is refused.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::{Experiment, SweepPlan, SweepStage};
use crate::error::{Error, Result};
use crate::files::write_atomic;

/// Seconds before the time limit at which Slurm sends USR1 to the batch script: enough for a stage
/// to finish its step, write a checkpoint and exit.
pub const GRACE_S: u32 = 120;

/// What `sweep slurm` was asked beyond the experiment file; `None` takes the experiment's
/// `resources` value.
#[derive(Debug, Clone, Default)]
pub struct SlurmOptions {
    /// The partition (`--partition`); none and an empty `resources.partition`: the cluster's default.
    pub partition: Option<String>,
    /// The time limit per array task (`--time`), in Slurm's format, e.g. `04:00:00` or `1-00:00:00`.
    pub time: Option<String>,
    /// GPUs per array task (`--gres=gpu:G`; 0 asks for none).
    pub gpus_per_job: Option<usize>,
    /// Write the scripts, submit nothing.
    pub dry_run: bool,
}

/// One level's job array: where its script goes, its text, and the stages it runs.
#[derive(Debug, Clone)]
pub struct BatchScript {
    pub level: usize,
    pub kind: &'static str,
    pub path: PathBuf,
    pub text: String,
    /// The plan indices of its stages (its array task ids), ascending.
    pub stages: Vec<usize>,
}

/// Writes the batch scripts of `plan`'s unfinished stages and, unless `options.dry_run`, submits
/// them with `sbatch`, printing each level's job id. Returns the scripts written (none when every
/// stage has finished).
pub fn run(exp: &Experiment, plan: &SweepPlan, options: &SlurmOptions) -> Result<Vec<PathBuf>> {
    let relce =
        std::env::current_exe().map_err(|e| Error::Input(format!("cannot locate the relce-gpu binary: {e}")))?;
    let cwd = std::env::current_dir().map_err(|e| Error::Input(format!("cannot read the working directory: {e}")))?;
    let scripts = scripts(exp, plan, options, &relce, &cwd)?;
    if scripts.is_empty() {
        println!("every stage of `{}` has finished: nothing to submit", exp.name);
        return Ok(Vec::new());
    }
    let dir = slurm_dir(exp);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io("creating directory", &dir, e))?;
    for script in &scripts {
        write_atomic(&script.path, &script.text)?;
    }
    if options.dry_run {
        for script in &scripts {
            println!(
                "level {} ({}): {} stages in {}",
                script.level,
                script.kind,
                script.stages.len(),
                script.path.display()
            );
        }
        println!("dry run: nothing submitted; `relce-gpu sweep slurm` without --dry-run submits them in this order");
    } else {
        submit(&scripts, "sbatch")?;
        println!(
            "each stage's console output goes to its run directory's log (`<run dir>.log`, read by `relce-gpu sweep status {}`); \
             Slurm's own output to {}",
            exp.file.display(),
            dir.display()
        );
    }
    Ok(scripts.into_iter().map(|s| s.path).collect())
}

/// The batch scripts of `plan`'s levels that have unfinished stages, in level order; `relce` is the
/// binary the tasks run and `cwd` their working directory (both as at submission).
pub fn scripts(
    exp: &Experiment,
    plan: &SweepPlan,
    options: &SlurmOptions,
    relce: &Path,
    cwd: &Path,
) -> Result<Vec<BatchScript>> {
    let directives = Directives::new(exp, options, cwd)?;
    let experiment = std::path::absolute(&exp.file).map_err(|e| Error::io("resolving", &exp.file, e))?;
    let mut scripts = Vec::new();
    for level in plan.levels() {
        // One array task per job (named by its first stage) with a stage unfinished.
        let unfinished = |job: usize| plan.members(job).iter().any(|&m| !plan.stages[m].done);
        let stages: Vec<&SweepStage> =
            level.iter().map(|&i| &plan.stages[i]).filter(|s| s.job == s.index && unfinished(s.index)).collect();
        let Some(first) = stages.first() else { continue };
        let (level, kind) = (first.level, first.kind);
        let path = slurm_dir(exp).join(format!("{level}-{kind}.sbatch"));
        let text = script_text(exp, plan, &directives, &stages, relce, &experiment)?;
        scripts.push(BatchScript { level, kind, path, text, stages: stages.iter().map(|s| s.index).collect() });
    }
    Ok(scripts)
}

/// Where the scripts and Slurm's own output files go.
fn slurm_dir(exp: &Experiment) -> PathBuf {
    exp.runs_root.join("slurm")
}

/// The `#SBATCH` values every level shares, checked.
struct Directives {
    cpus: usize,
    time: String,
    mem: String,
    partition: Option<String>,
    gpus: usize,
    chdir: String,
    output: String,
}

impl Directives {
    fn new(exp: &Experiment, options: &SlurmOptions, cwd: &Path) -> Result<Self> {
        let resources = &exp.resources;
        let time = options.time.clone().unwrap_or_else(|| resources.time.clone());
        if time.is_empty() || !time.bytes().all(|b| b.is_ascii_digit() || b == b':' || b == b'-') {
            return Err(Error::Input(format!(
                "time limit `{time}`: expected Slurm's format, e.g. 04:00:00 or 1-00:00:00 (--time or the experiment's resources.time)"
            )));
        }
        let partition =
            options.partition.clone().or_else(|| Some(resources.partition.clone())).filter(|p| !p.is_empty());
        if let Some(p) = &partition
            && !p.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.,".contains(&b))
        {
            return Err(Error::Input(format!(
                "partition `{p}`: expected a Slurm partition name (letters, digits, `-`, `_`, `.`; several separated by `,`)"
            )));
        }
        if !resources.mem.bytes().all(|b| b.is_ascii_alphanumeric()) || resources.mem.is_empty() {
            return Err(Error::Input(format!(
                "resources.mem `{}` in {}: expected Slurm's memory format, e.g. 8G or 4000M",
                resources.mem,
                exp.file.display()
            )));
        }
        Ok(Directives {
            cpus: resources.cpus_per_job,
            time,
            mem: resources.mem.clone(),
            partition,
            gpus: options.gpus_per_job.unwrap_or(resources.gpus_per_job),
            chdir: directive_path(cwd, "the working directory")?,
            output: format!("{}/%x-%A_%a.out", directive_path(&slurm_dir(exp), "the experiment's runs_root")?),
        })
    }
}

/// `path` as an `#SBATCH` value: Slurm splits those lines at whitespace and expands `%` patterns in
/// file names, so paths holding either (or quotes, backslashes) are refused rather than mangled.
fn directive_path(path: &Path, what: &str) -> Result<String> {
    let text = path.to_str().unwrap_or_default();
    if text.is_empty() || text.contains(|c: char| c.is_whitespace() || "\"'\\%".contains(c)) {
        return Err(Error::Input(format!(
            "{what} `{}`: Slurm's #SBATCH lines cannot hold a path with whitespace, quotes, backslashes or `%`; \
             use a path without them",
            path.display()
        )));
    }
    Ok(text.to_string())
}

/// The batch script of one level's unfinished jobs, by their first `stages`.
fn script_text(
    exp: &Experiment,
    plan: &SweepPlan,
    d: &Directives,
    stages: &[&SweepStage],
    relce: &Path,
    experiment: &Path,
) -> Result<String> {
    let (level, kind) = (stages[0].level, stages[0].kind);
    let name = format!("{}-{kind}", exp.name);
    if name.contains(|c: char| c.is_whitespace() || "\"'\\%".contains(c)) {
        return Err(Error::Input(format!(
            "experiment name `{}` ({}): a Slurm job name cannot hold whitespace, quotes, backslashes or `%`",
            exp.name,
            exp.file.display()
        )));
    }
    let indices: Vec<usize> = stages.iter().map(|s| s.index).collect();
    let mut t = String::new();
    t.push_str("#!/bin/bash\n");
    t.push_str(&format!(
        "# Written by `relce-gpu sweep slurm` for the experiment `{}` ({}): the level-{level} ({kind}) stages\n\
         # unfinished when it was written, one array task each; the task id is the stage's index in\n\
         # `relce-gpu sweep plan`. Each level is submitted to start after the previous one has ended.\n",
        exp.name,
        experiment.display()
    ));
    let mut directive = |line: String| t.push_str(&format!("#SBATCH {line}\n"));
    directive(format!("--job-name={name}"));
    directive(format!("--array={}", compress(&indices)));
    directive("--requeue".to_string());
    directive(format!("--signal=B:USR1@{GRACE_S}"));
    directive(format!("--cpus-per-task={}", d.cpus));
    directive(format!("--time={}", d.time));
    directive(format!("--mem={}", d.mem));
    if let Some(p) = &d.partition {
        directive(format!("--partition={p}"));
    }
    if d.gpus > 0 {
        directive(format!("--gres=gpu:{}", d.gpus));
    }
    directive(format!("--chdir={}", d.chdir));
    directive(format!("--output={}", d.output));
    directive("--open-mode=append".to_string());
    t.push_str("#\n# array task id → stage (algo, run directory), with the stages its job runs beside it:\n");
    for s in stages {
        let others: Vec<String> =
            plan.members(s.index).into_iter().filter(|&m| m != s.index).map(|m| m.to_string()).collect();
        let with = if others.is_empty() { String::new() } else { format!("  + stages {}", others.join(", ")) };
        t.push_str(&format!("#   {:>4}  {:<8} {}{with}\n", s.index, s.algo, s.dir.display()));
    }
    t.push_str(&format!(
        r#"
set -u
relce={relce}
experiment={experiment}
index=$SLURM_ARRAY_TASK_ID
export RAYON_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-1}}
log=$("$relce" sweep task "$experiment" --index "$index" --log-path) || exit 2
mkdir -p -- "${{log%/*}}" || exit 2
echo "sweep slurm: array task ${{SLURM_ARRAY_JOB_ID}}_$index (restart ${{SLURM_RESTART_COUNT:-0}}) starts stage $index on $(hostname) at $(date -u +%FT%TZ); its output goes to $log"

# Slurm signals this shell only (B:USR1 before the time limit; SIGTERM on requeue, preemption or
# scancel): forward both to the task, which checkpoints and exits 3. USR1 is remembered: only then
# does this script requeue the task itself (Slurm requeues by itself after its own SIGTERM, and a
# cancelled job must stay cancelled).
task=
stop=
trap 'stop=USR1; [ -z "$task" ] || kill -USR1 "$task" 2>/dev/null' USR1
trap 'stop=${{stop:-TERM}}; [ -z "$task" ] || kill -TERM "$task" 2>/dev/null' TERM
"$relce" sweep task "$experiment" --index "$index" >>"$log" 2>&1 &
task=$!
[ -z "$stop" ] || kill -"$stop" "$task" 2>/dev/null
# `wait` returns early when a trapped signal arrives: wait again while the task runs; bash keeps
# the status of a finished child, so the last `wait` returns the task's own exit code.
while kill -0 "$task" 2>/dev/null; do wait "$task"; done
wait "$task"
code=$?
echo "sweep slurm: stage $index exited with $code at $(date -u +%FT%TZ)"
if [ "$code" -eq 3 ] && [ "$stop" = USR1 ]; then
    echo "sweep slurm: stage $index stopped with a checkpoint before the time limit; requeueing ${{SLURM_ARRAY_JOB_ID}}_$index"
    scontrol requeue "${{SLURM_ARRAY_JOB_ID}}_$index"
fi
exit "$code"
"#,
        relce = shell_quote(relce),
        experiment = shell_quote(experiment),
    ));
    Ok(t)
}

/// Sorted, distinct `indices` as a Slurm array spec: runs of consecutive ones as `a-b`, e.g.
/// `0-2,5,7-8`.
pub fn compress(indices: &[usize]) -> String {
    let mut sorted = indices.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let mut parts = Vec::new();
    let mut i = 0;
    while i < sorted.len() {
        let start = sorted[i];
        while i + 1 < sorted.len() && sorted[i + 1] == sorted[i] + 1 {
            i += 1;
        }
        parts.push(if sorted[i] == start { start.to_string() } else { format!("{start}-{}", sorted[i]) });
        i += 1;
    }
    parts.join(",")
}

/// `path` in single quotes for bash (a `'` inside written as `'\''`).
fn shell_quote(path: &Path) -> String {
    format!("'{}'", path.to_string_lossy().replace('\'', r"'\''"))
}

/// The arguments of `sbatch` for one level's script, after the level submitted before it (if any).
///
/// `afterany`, not `afterok`: a stage whose dependency did not finish refuses to run (exit 2), so a
/// failed stage stops only its own dependents, while `afterok` would leave every task of the later
/// levels pending forever after one failure. Nor `aftercorr`: it pairs array task ids across arrays,
/// and a stage's dependencies are not the same task ids one level up.
pub fn sbatch_args(previous_job: Option<&str>, script: &Path) -> Vec<String> {
    let mut args = vec!["--parsable".to_string()];
    if let Some(job) = previous_job {
        args.push(format!("--dependency=afterany:{job}"));
    }
    args.push(script.to_string_lossy().into_owned());
    args
}

/// The job id in `sbatch --parsable`'s output (`ID` or `ID;CLUSTER`).
pub fn parse_job_id(stdout: &str) -> Option<String> {
    let id = stdout.trim().split(';').next()?.trim();
    (!id.is_empty() && id.bytes().all(|b| b.is_ascii_digit())).then(|| id.to_string())
}

/// Submits `scripts` in order through `sbatch` (the program), each after the previous one.
fn submit(scripts: &[BatchScript], sbatch: &str) -> Result<()> {
    let mut submitted: Vec<String> = Vec::new();
    let failed = |submitted: &[String], detail: String| {
        let so_far = match submitted {
            [] => String::new(),
            jobs => format!(" (already submitted: {}; `scancel` them before submitting again)", jobs.join(", ")),
        };
        Error::Input(format!("{detail}{so_far}"))
    };
    for script in scripts {
        let args = sbatch_args(submitted.last().map(String::as_str), &script.path);
        let out = match Command::new(sbatch).args(&args).output() {
            Ok(out) => out,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(failed(
                    &submitted,
                    "sbatch not found: run on a Slurm login node or use `relce-gpu sweep run`".to_string(),
                ));
            }
            Err(e) => return Err(failed(&submitted, format!("cannot run {sbatch}: {e}"))),
        };
        let stdout = String::from_utf8_lossy(&out.stdout);
        let id = match parse_job_id(&stdout) {
            Some(id) if out.status.success() => id,
            _ => {
                let stderr = String::from_utf8_lossy(&out.stderr);
                return Err(failed(
                    &submitted,
                    format!("{sbatch} {} failed ({}): {}{}", args.join(" "), out.status, stdout.trim(), stderr.trim()),
                ));
            }
        };
        println!(
            "level {} ({}): job {id}, array tasks {} ({} stages)",
            script.level,
            script.kind,
            compress(&script.stages),
            script.stages.len()
        );
        submitted.push(id);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment;

    /// `relce` and `rnn-sac` on the pendulum with seeds 0 and 1, runs under `<dir>/runs`; `extra`
    /// goes into `[resources]`.
    fn experiment_in(dir: &Path, extra: &str) -> Experiment {
        std::fs::create_dir_all(dir).unwrap();
        let file = dir.join("tiny.toml");
        let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let text = format!(
            "[experiment]\nmethods = [\"relce\", \"rnn-sac\"]\ntasks = [\"invertedpendulum-replay\"]\nseeds = [0, 1]\n\
             pipelines = {configs:?}\nruns_root = {runs:?}\n\n[resources]\ncpus_per_job = 2\ntime = \"04:00:00\"\n\
             mem = \"8G\"\n{extra}\n",
            runs = dir.join("runs"),
        );
        std::fs::write(&file, text).unwrap();
        experiment::read(&file).unwrap()
    }

    fn scratch(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("relce-slurm-unit-{name}-{}", std::process::id()))
    }

    /// The plan with stages 0 (the dataset), 2 (seed 1's COMBO) and 5 (one online run) finished.
    fn plan_of(exp: &Experiment) -> SweepPlan {
        let mut plan = experiment::plan(exp).unwrap();
        assert_eq!(plan.levels(), [vec![0], vec![1, 2], vec![3, 4, 5, 6]], "1 dataset, 2 COMBO, 4 online stages");
        for i in [0, 2, 5] {
            plan.stages[i].done = true;
        }
        plan
    }

    fn scripts_of(exp: &Experiment, options: &SlurmOptions) -> Result<Vec<BatchScript>> {
        scripts(exp, &plan_of(exp), options, Path::new("/opt/relce gpu/relce-gpu"), Path::new("/work/here"))
    }

    fn directives(text: &str) -> Vec<&str> {
        text.lines().filter_map(|l| l.strip_prefix("#SBATCH ")).collect()
    }

    #[test]
    fn compress_joins_consecutive_indices_into_ranges() {
        assert_eq!(compress(&[0, 1, 2, 5, 7, 8]), "0-2,5,7-8");
        assert_eq!(compress(&[9, 3, 4, 3]), "3-4,9");
        assert_eq!(compress(&[6]), "6");
        assert_eq!(compress(&[]), "");
    }

    #[test]
    fn one_script_per_level_with_unfinished_stages_holding_only_those() {
        let dir = scratch("levels");
        let exp = experiment_in(&dir, "");
        let scripts = scripts_of(&exp, &SlurmOptions::default()).unwrap();
        let summary: Vec<(usize, &str, Vec<usize>)> =
            scripts.iter().map(|s| (s.level, s.kind, s.stages.clone())).collect();
        assert_eq!(summary, vec![(1, "offline", vec![1]), (2, "online", vec![3, 4, 6])]);
        assert_eq!(scripts[0].path, dir.join("runs/slurm/1-offline.sbatch"));
        assert!(directives(&scripts[0].text).contains(&"--array=1"));
        assert!(directives(&scripts[1].text).contains(&"--array=3-4,6"));
        let plan = plan_of(&exp);
        assert!(
            scripts[1].text.contains(&plan.stages[6].dir.display().to_string()),
            "the script lists its stages' dirs"
        );
    }

    #[test]
    fn with_seeds_per_job_an_array_task_runs_a_job_of_several_seeds_stages() {
        let dir = scratch("grouped");
        let mut exp = experiment_in(&dir, "");
        exp.seeds_per_job = 2;
        let plan = plan_of(&exp);
        let jobs: Vec<Vec<usize>> = plan.jobs().into_iter().map(|j| plan.members(j)).collect();
        assert_eq!(jobs, vec![vec![0], vec![1, 2], vec![3, 5], vec![4, 6]]);
        let scripts = scripts_of(&exp, &SlurmOptions::default()).unwrap();
        let summary: Vec<(usize, Vec<usize>)> = scripts.iter().map(|s| (s.level, s.stages.clone())).collect();
        // Seed 1's COMBO (2) and ReLCE (5) finished, but their jobs did not.
        assert_eq!(summary, vec![(1, vec![1]), (2, vec![3, 4])]);
        assert!(directives(&scripts[1].text).contains(&"--array=3-4"));
        assert!(scripts[1].text.contains("+ stages 5"), "{}", scripts[1].text);
    }

    #[test]
    fn directives_follow_the_resources_and_the_options() {
        let dir = scratch("directives");
        let exp = experiment_in(&dir, "");
        let text = &scripts_of(&exp, &SlurmOptions::default()).unwrap()[1].text;
        assert!(text.starts_with("#!/bin/bash\n"));
        let d = directives(text);
        let output = format!("--output={}/runs/slurm/%x-%A_%a.out", dir.display());
        for expected in [
            "--job-name=tiny-online",
            "--requeue",
            "--signal=B:USR1@120",
            "--cpus-per-task=2",
            "--time=04:00:00",
            "--mem=8G",
            "--chdir=/work/here",
            &output,
            "--open-mode=append",
        ] {
            assert!(d.contains(&expected), "missing {expected} in {d:?}");
        }
        assert!(!d.iter().any(|l| l.starts_with("--partition") || l.starts_with("--gres")), "{d:?}");

        let options = SlurmOptions {
            partition: Some("gpu".to_string()),
            time: Some("1-00:00:00".to_string()),
            gpus_per_job: Some(2),
            dry_run: true,
        };
        let text = scripts_of(&exp, &options).unwrap().remove(0).text;
        let d = directives(&text);
        for expected in ["--partition=gpu", "--time=1-00:00:00", "--gres=gpu:2"] {
            assert!(d.contains(&expected), "missing {expected} in {d:?}");
        }
    }

    #[test]
    fn the_resources_partition_and_gpus_apply_unless_overridden() {
        let exp = experiment_in(&scratch("partition"), "partition = \"long\"\ngpus_per_job = 1\n");
        let text = scripts_of(&exp, &SlurmOptions::default()).unwrap().remove(0).text;
        assert!(directives(&text).contains(&"--partition=long") && directives(&text).contains(&"--gres=gpu:1"));
        let none = SlurmOptions { gpus_per_job: Some(0), partition: Some("short".into()), ..SlurmOptions::default() };
        let text = scripts_of(&exp, &none).unwrap().remove(0).text;
        assert!(!text.contains("--gres"), "--gpus-per-job 0 should ask for no GPU");
        assert!(directives(&text).contains(&"--partition=short"));
    }

    #[test]
    fn the_body_runs_the_task_of_its_array_id_with_absolute_quoted_paths() {
        let dir = scratch("body");
        let exp = experiment_in(&dir, "");
        let text = scripts_of(&exp, &SlurmOptions::default()).unwrap().remove(0).text;
        assert!(text.contains("relce='/opt/relce gpu/relce-gpu'\n"), "{text}");
        assert!(text.contains(&format!("experiment='{}/tiny.toml'\n", dir.display())), "{text}");
        assert!(text.contains(r#""$relce" sweep task "$experiment" --index "$index" --log-path"#));
        assert!(text.contains(r#""$relce" sweep task "$experiment" --index "$index" >>"$log" 2>&1 &"#));
        assert!(text.contains("export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}"));
        assert!(text.contains(r#"scontrol requeue "${SLURM_ARRAY_JOB_ID}_$index""#));
        assert_eq!(shell_quote(Path::new("/a/it's")), r"'/a/it'\''s'");
    }

    #[test]
    fn nothing_to_write_when_every_stage_has_finished() {
        let exp = experiment_in(&scratch("finished"), "");
        let mut plan = plan_of(&exp);
        plan.stages.iter_mut().for_each(|s| s.done = true);
        let scripts = scripts(&exp, &plan, &SlurmOptions::default(), Path::new("/r"), Path::new("/w")).unwrap();
        assert!(scripts.is_empty());
    }

    #[test]
    fn later_levels_depend_on_the_previous_submitted_job_with_afterany() {
        let script = Path::new("/x/runs/slurm/2-online.sbatch");
        assert_eq!(sbatch_args(None, script), ["--parsable", "/x/runs/slurm/2-online.sbatch"]);
        assert_eq!(
            sbatch_args(Some("4711"), script),
            ["--parsable", "--dependency=afterany:4711", "/x/runs/slurm/2-online.sbatch"]
        );
    }

    #[test]
    fn job_ids_are_read_from_parsable_output() {
        assert_eq!(parse_job_id("4711\n").as_deref(), Some("4711"));
        assert_eq!(parse_job_id("4711;cluster\n").as_deref(), Some("4711"));
        assert_eq!(parse_job_id("sbatch: error: Batch job submission failed"), None);
        assert_eq!(parse_job_id(""), None);
    }

    #[test]
    fn bad_values_are_refused_with_what_to_fix() {
        let exp = experiment_in(&scratch("bad"), "");
        let bad_time = SlurmOptions { time: Some("4 hours".to_string()), ..SlurmOptions::default() };
        let e = scripts_of(&exp, &bad_time).unwrap_err().to_string();
        assert!(e.contains("time limit `4 hours`") && e.contains("04:00:00"), "{e}");
        let bad_partition = SlurmOptions { partition: Some("a b".to_string()), ..SlurmOptions::default() };
        let e = scripts_of(&exp, &bad_partition).unwrap_err().to_string();
        assert!(e.contains("partition `a b`"), "{e}");
        let spaced = experiment_in(&scratch("my runs"), "");
        let e = scripts_of(&spaced, &SlurmOptions::default()).unwrap_err().to_string();
        assert!(e.contains("runs_root") && e.contains("whitespace"), "{e}");
        let mut mem = experiment_in(&scratch("mem"), "");
        mem.resources.mem = "8 G".to_string();
        let e = scripts_of(&mem, &SlurmOptions::default()).unwrap_err().to_string();
        assert!(e.contains("resources.mem `8 G`"), "{e}");
    }
}
