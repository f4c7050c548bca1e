//! `sweep status` on a hand-made run tree: each run's state is its first unfinished stage's (done,
//! running while another process holds the stage's lock, failed, interrupted, pending), with that
//! stage's last logged step and the online stage's latest score (its final evaluation's when written).

use std::path::Path;

use relce_gpu::experiment::status::{State, status};
use relce_gpu::experiment::{self, SweepPlan};

use super::write_tiny;
use crate::runs::scratch;

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().expect("parent")).expect("dirs");
    std::fs::write(path, text).expect("should write");
}

const EVAL_HEADER: &str = "step,episode,return,length,normalized,mass_ratio,damping_ratio,seed\n";

#[test]
fn status_reads_a_hand_made_run_tree() {
    let dir = scratch("sweep-status");
    let file = write_tiny(&dir, "exp", &[0, 1, 2], 300);
    let plan: SweepPlan = experiment::plan(&experiment::read(&file).expect("reads")).expect("plans");
    let find = |algo: &str, seed: u64| {
        let run = plan.runs.iter().find(|r| r.method == algo && r.seed == seed).expect("run");
        run.stages.iter().map(|&i| &plan.stages[i]).collect::<Vec<_>>()
    };
    let done = |d: &Path| write(&d.join("stage.json"), "{}");
    // The dataset finished; ReLCE seed 0 finished with a final evaluation (mean 50) after others (last 7).
    let relce0 = find("relce", 0);
    done(&relce0[0].dir);
    done(&relce0[1].dir);
    done(&relce0[2].dir);
    write(&relce0[2].dir.join("eval.csv"), &format!("{EVAL_HEADER}0,0,70,70,7,1,1,5\n300,0,70,70,7,1,1,5\n"));
    write(
        &relce0[2].dir.join("final_eval.csv"),
        &format!("{EVAL_HEADER}300,0,400,400,40,1,1,9\n300,1,600,600,60,2,1,9\n"),
    );
    // ReLCE seed 1: COMBO interrupted at step 25.
    let relce1 = find("relce", 1);
    write(&relce1[1].dir.join("config.toml"), "");
    write(&relce1[1].dir.join("progress.csv"), "step,epoch,wall_time\n0,,1\n25,0,2\n");
    // ReLCE seed 2: COMBO failed.
    let relce2 = find("relce", 2);
    write(&relce2[1].failure_path(), "{\"error\": \"boom\"}");
    // RNN SAC seed 1 running (this process holds its lock), at step 100 with one evaluation.
    let rnn1 = find("rnn-sac", 1);
    let _lock = relce_gpu::run::dir::lock(&rnn1[0].dir).expect("lock");
    write(&rnn1[0].dir.join("config.toml"), "");
    write(&rnn1[0].dir.join("progress.csv"), "step,epoch,wall_time\n0,,1\n100,,2\n");
    write(&rnn1[0].dir.join("eval.csv"), &format!("{EVAL_HEADER}0,0,10,10,1,1,1,5\n0,1,30,30,3,1,1,5\n"));

    let states = status(&plan);
    let of = |algo: &str, seed: u64| {
        let i = plan.runs.iter().position(|r| r.method == algo && r.seed == seed).expect("run");
        states[i].clone()
    };
    let r = of("relce", 0);
    assert_eq!((r.state, r.stage.0, r.score), (State::Done, "online", Some(50.0)));
    let r = of("relce", 1);
    assert_eq!((r.state, r.stage.0, r.step), (State::Interrupted, "offline", Some(25)));
    assert_eq!(of("relce", 2).state, State::Failed);
    let r = of("rnn-sac", 1);
    assert_eq!((r.state, r.step, r.score), (State::Running, Some(100), Some(2.0)));
    let r = of("rnn-sac", 0);
    assert_eq!((r.state, r.step, r.score), (State::Pending, None, None));
}
