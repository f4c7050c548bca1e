//! What must never pass silently (issue 23): a write that runs out of disk publishes nothing; NaN or
//! ±inf in the arrays is refused for training and counted by `data inspect`; a file of no usable
//! transitions and a directory given as a file are refused by name.

use std::path::{Path, PathBuf};
use std::process::Command;

use relce_gpu::Error;
use relce_gpu::data::Dataset;

use super::{h5py, hopper_dataset};
use crate::runs::{assert_exit, bin, scratch, stderr};

/// A tmpfs of `bytes` mounted on `dir` (as root, which the suite is run as), unmounted on drop. Panics
/// when it cannot be mounted: the test it serves is not skipped.
struct SmallDisk(PathBuf);

impl SmallDisk {
    fn mount(dir: &Path, bytes: u64) -> SmallDisk {
        std::fs::create_dir_all(dir).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}")])
            .arg("tmpfs")
            .arg(dir)
            .output()
            .expect("should run mount");
        assert!(
            out.status.success(),
            "mounting a {bytes}-byte tmpfs on {} failed (this test needs root): {}",
            dir.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        SmallDisk(dir.to_path_buf())
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_write_that_runs_out_of_disk_fails_and_publishes_nothing() {
    let dir = scratch("data-full-disk");
    // Small enough that libhdf5 keeps every chunk in its cache until the file is closed: the write
    // that fails is the one at close, which is the one that used to be lost.
    let ds = hopper_dataset(6000);
    let fits = dir.join("hopper-fits.hdf5");
    ds.write(&fits).unwrap();
    let size = std::fs::metadata(&fits).unwrap().len();

    let small = dir.join("small");
    let _disk = SmallDisk::mount(&small, (size / 2).max(4096));
    let path = small.join("hopper-full.hdf5");
    let err = ds.write(&path).expect_err("a file twice the disk's size cannot be written");
    let text = err.to_string();
    assert!(matches!(err, Error::Dataset { path: ref p, .. } if *p == path), "{err:?}");
    assert!(text.contains("hopper-full.hdf5"), "the message names the file: {text}");
    assert!(text.contains("No space left on device"), "the message gives the OS error: {text}");
    let left: Vec<_> = std::fs::read_dir(&small).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(left.is_empty(), "nothing published and no temporary file left: {left:?}");
}

/// A hopper file (next_observations present) with NaN at observations[2, 5] and [4, 0], +inf in
/// rewards[3] and -inf in next_observations[1, 10].
const NON_FINITE: &str = r#"
import sys, h5py, numpy as np
n = 6
obs = np.arange(n * 11, dtype=np.float32).reshape(n, 11)
nxt = obs + 11
obs[2, 5] = np.nan; obs[4, 0] = np.nan
nxt[1, 10] = -np.inf
rew = np.ones(n, dtype=np.float32); rew[3] = np.inf
with h5py.File(sys.argv[1], 'w') as f:
    f['observations'] = obs
    f['next_observations'] = nxt
    f['actions'] = np.zeros((n, 3), dtype=np.float32)
    f['rewards'] = rew
    f['terminals'] = np.zeros(n, dtype=bool)
    f['timeouts'] = np.zeros(n, dtype=bool)
"#;

#[test]
fn non_finite_values_are_refused_for_training_and_counted_by_inspect() {
    let dir = scratch("data-non-finite");
    let path = dir.join("hopper-nan.hdf5");
    h5py(NON_FINITE, &[&path]);
    let err = Dataset::load(&path, None).expect_err("a NaN observation must not reach training");
    let text = err.to_string();
    let Error::Dataset { path: p, key, detail } = &err else { panic!("expected Error::Dataset, got {err:?}") };
    assert_eq!((p, key.as_str()), (&path, "observations"), "{text}");
    assert!(detail.contains("2 non-finite") && detail.contains("row 2, column 5"), "{text}");
    assert!(detail.contains("rewards") && detail.contains("next_observations"), "the other keys named: {text}");
    assert!(text.contains("hopper-nan.hdf5"), "{text}");

    // `data inspect` shows the file (exit 0) and counts the values per key.
    let out = bin().args(["data", "inspect", "--json"]).arg(&path).output().unwrap();
    assert_exit(&out, 0);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let count = |key: &str| {
        let keys = j["keys"].as_array().unwrap();
        keys.iter().find(|k| k["key"] == key).unwrap_or_else(|| panic!("{key} listed"))["non_finite"].clone()
    };
    assert_eq!(count("observations"), 2);
    assert_eq!(count("rewards"), 1);
    assert_eq!(count("next_observations"), 1);
    assert_eq!(count("actions"), 0);
    assert_eq!(count("terminals"), serde_json::Value::Null, "flags are not counted");
    let out = bin().args(["data", "inspect"]).arg(&path).output().unwrap();
    assert_exit(&out, 0);
    let text = String::from_utf8_lossy(&out.stdout);
    let warned: Vec<&str> = text.lines().filter(|l| l.contains("warning: ")).collect();
    assert_eq!(warned.len(), 3, "one warning per key with NaN/inf: {text}");
    assert!(warned[0].contains("observations") && warned[0].contains("2 NaN/inf values"), "{text}");
}

/// No next_observations; every row a time-out (or the last): nothing is left to learn from.
const ALL_TIME_OUTS: &str = r#"
import sys, h5py, numpy as np
n = 3
with h5py.File(sys.argv[1], 'w') as f:
    f['observations'] = np.zeros((n, 11), dtype=np.float32)
    f['actions'] = np.zeros((n, 3), dtype=np.float32)
    f['rewards'] = np.ones(n, dtype=np.float32)
    f['terminals'] = np.zeros(n, dtype=bool)
    f['timeouts'] = np.ones(n, dtype=bool)
"#;

#[test]
fn a_file_of_no_usable_transitions_is_refused_by_name() {
    let dir = scratch("data-no-transitions");
    let path = dir.join("hopper-timeouts.hdf5");
    h5py(ALL_TIME_OUTS, &[&path]);
    let err = Dataset::load(&path, None).expect_err("0 transitions must not load for training");
    let text = err.to_string();
    assert!(matches!(err, Error::Dataset { path: ref p, .. } if *p == path), "{err:?}");
    assert!(text.contains("hopper-timeouts.hdf5") && text.contains("no usable transitions"), "{text}");
    assert!(text.contains("3 rows") && text.contains("next_observations"), "says why: {text}");
    // Inspection still shows it.
    let out = bin().args(["data", "inspect"]).arg(&path).output().unwrap();
    assert_exit(&out, 0);
    assert!(String::from_utf8_lossy(&out.stdout).contains("loads as      0 transitions"));
}

#[test]
fn a_directory_is_not_read_as_a_dataset() {
    let dir = scratch("data-dir-given");
    let err = Dataset::load(&dir, None).expect_err("a directory is no dataset");
    assert!(matches!(err, Error::Dataset { path: ref p, .. } if *p == dir), "{err:?}");
    let out = bin().args(["data", "inspect"]).arg(&dir).output().unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains(&dir.display().to_string()) && err.contains("is a directory; expected an HDF5 file"), "{err}");
    assert!(!err.contains("H5F"), "no raw HDF5 error stack: {err}");
}

#[test]
fn a_dataset_too_small_for_the_dynamics_split_says_how_many_transitions_it_needs() {
    let dir = scratch("data-too-small");
    hopper_dataset(3).write(&dir.join("hopper-tiny.hdf5")).unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/offline/hopper-medium.toml");
    let out = bin()
        .arg("offline")
        .arg("--config")
        .arg(&config)
        .args(["--device", "cpu", "--set", "dataset.files=[\"hopper-tiny.hdf5\"]", "--set"])
        .arg(format!("run.data_dir=\"{}\"", dir.display()))
        .arg("--run-dir")
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("3 transitions") && err.contains("needs at least 5 transitions"), "{err}");
}
