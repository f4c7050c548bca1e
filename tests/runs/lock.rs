//! The run directory's lock: while one process runs in a directory, a second one (a fresh start or
//! `--resume auto`) is refused with exit 2 naming the holder's pid, before it touches any file.

use std::process::Stdio;

use super::{assert_exit, event_file, run_toy, scratch, stderr, toy_command, toy_config, wait_for};

#[test]
fn a_second_process_on_a_running_run_dir_exits_2_naming_the_holder_and_touches_nothing() {
    let root = scratch("lock-second");
    // 40 ms per step: about 5 s, long enough for two refused starts while it runs.
    let cfg = toy_config(&root, "step_sleep_ms = 40");
    let dir = root.join("run");
    let mut first = toy_command(&cfg, &dir, &[]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    assert!(wait_for(&dir.join("ckpt/step_0000000020"), &mut first), "the run ended before its first checkpoint");
    let holder = format!("pid {} on host", first.id());
    for extra in [&[][..], &["--resume", "auto"][..]] {
        let out = run_toy(&cfg, &dir, extra);
        assert_exit(&out, 2);
        let err = stderr(&out);
        assert!(err.contains(&holder) && err.contains(&dir.display().to_string()), "{extra:?}: {err}");
        assert!(!err.contains("pass `--resume auto`"), "{extra:?}: no advice to resume a run in use: {err}");
    }
    assert!(first.try_wait().unwrap().is_none(), "the first run ended before the second ones were refused");
    assert_exit(&first.wait_with_output().unwrap(), 0);

    // The first run's files are its own: every log row once, no NUL bytes, one event file, no resume.
    let csv = std::fs::read_to_string(dir.join("progress.csv")).unwrap();
    assert!(!csv.contains('\0'), "NUL bytes in progress.csv");
    let steps: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    let expected: Vec<String> = (1..=24).map(|i| (5 * i).to_string()).collect();
    assert_eq!(steps, expected, "progress.csv rows");
    event_file(&dir);
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["resumes"].as_array().unwrap().len(), 0);
    // Released at exit: the run can be resumed now.
    assert_exit(&run_toy(&cfg, &dir, &["--resume", "auto"]), 0);
}

#[test]
fn a_lock_left_by_a_dead_process_does_not_block_and_a_held_one_is_refused() {
    let root = scratch("lock-held");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    // A lock file with a dead holder's pid, as `kill -9` leaves it: the kernel dropped the lock.
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(".lock"), "pid 999999 on host gone\n").unwrap();
    assert_exit(&run_toy(&cfg, &dir, &[]), 0);
    // Held by another open file (this test), the run is refused before anything is written.
    let lock = std::fs::OpenOptions::new().write(true).open(dir.join(".lock")).unwrap();
    lock.try_lock().unwrap();
    std::fs::write(dir.join(".lock"), "pid 4242 on host elsewhere\n").unwrap();
    let before = std::fs::read(dir.join("progress.csv")).unwrap();
    let out = run_toy(&cfg, &dir, &["--resume", "auto"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("in use by pid 4242 on host elsewhere"), "{}", stderr(&out));
    assert_eq!(std::fs::read(dir.join("progress.csv")).unwrap(), before);
    drop(lock);
    assert_exit(&run_toy(&cfg, &dir, &["--resume", "auto"]), 0);
}
