//! Build script: (1) links MuJoCo 2.2.2 (Debian's `libmujoco-dev`) and checks that its header is the
//! version the hand-written bindings in `src/env/ffi.rs` were transcribed from; (2) records the git
//! commit relce-gpu is built from (`RELCE_GPU_GIT_COMMIT`, written to each run's meta.json), or
//! `unknown` outside a git checkout.
//!
//! Debian's package ships no pkg-config file (only a CMake config), so the header and library are
//! looked up in the standard locations, or in `MUJOCO_INCLUDE_DIR` / `MUJOCO_LIB_DIR` when set.
//! A missing header or library fails the build with a message naming the package to install.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The MuJoCo version (`mjVERSION_HEADER`) the FFI layout in `src/env/ffi.rs` matches.
const MUJOCO_VERSION: u32 = 222;
const INSTALL_HINT: &str = "install the Debian package `libmujoco-dev` (MuJoCo 2.2.2): \
     `sudo apt-get install libmujoco-dev`, or point MUJOCO_INCLUDE_DIR / MUJOCO_LIB_DIR at a MuJoCo 2.2.2 install";

/// Links MuJoCo and checks its header's version.
fn link_mujoco() {
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=MUJOCO_INCLUDE_DIR");
    println!("cargo::rerun-if-env-changed=MUJOCO_LIB_DIR");

    let include_dirs = candidates("MUJOCO_INCLUDE_DIR", &["/usr/include", "/usr/local/include"]);
    let Some(header) = include_dirs.iter().map(|dir| dir.join("mujoco/mujoco.h")).find(|p| p.is_file()) else {
        fail(&format!("MuJoCo header `mujoco/mujoco.h` not found (looked in {}); {INSTALL_HINT}", show(&include_dirs)));
        return;
    };
    println!("cargo::rerun-if-changed={}", header.display());
    match header_version(&header) {
        Some(MUJOCO_VERSION) => {}
        Some(other) => {
            fail(&format!(
                "{} declares MuJoCo version {other}, but relce-gpu's bindings are written for {MUJOCO_VERSION} \
                 (the struct layouts differ between versions); {INSTALL_HINT}",
                header.display()
            ));
            return;
        }
        None => {
            fail(&format!(
                "{} has no `#define mjVERSION_HEADER`; is it a MuJoCo header? {INSTALL_HINT}",
                header.display()
            ));
            return;
        }
    }

    let lib_dirs = candidates(
        "MUJOCO_LIB_DIR",
        &["/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib", "/usr/local/lib"],
    );
    let Some(lib_dir) = lib_dirs.iter().find(|dir| dir.join("libmujoco.so").exists()) else {
        fail(&format!("MuJoCo library `libmujoco.so` not found (looked in {}); {INSTALL_HINT}", show(&lib_dirs)));
        return;
    };
    println!("cargo::rustc-link-search=native={}", lib_dir.display());
    println!("cargo::rustc-link-lib=dylib=mujoco");
    // The layout test compiles a C program against the same header.
    println!(
        "cargo::rustc-env=RELCE_MUJOCO_INCLUDE_DIR={}",
        header.parent().and_then(Path::parent).unwrap_or(Path::new("/usr/include")).display()
    );
}

/// The directory named by `var` when set, else the defaults.
fn candidates(var: &str, defaults: &[&str]) -> Vec<PathBuf> {
    match std::env::var_os(var) {
        Some(dir) if !dir.is_empty() => vec![PathBuf::from(dir)],
        _ => defaults.iter().map(PathBuf::from).collect(),
    }
}

fn show(dirs: &[PathBuf]) -> String {
    dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
}

/// Reads `#define mjVERSION_HEADER NNN` from `mujoco.h`.
fn header_version(header: &Path) -> Option<u32> {
    let text = std::fs::read_to_string(header).ok()?;
    text.lines().find_map(|line| {
        let rest = line.trim().strip_prefix("#define")?.trim();
        let value = rest.strip_prefix("mjVERSION_HEADER")?;
        value.trim().parse().ok()
    })
}

fn fail(message: &str) {
    println!("cargo::error={message}");
}

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    if !out.status.success() {
        return None;
    }
    Some(String::from_utf8(out.stdout).ok()?.trim().to_string()).filter(|s| !s.is_empty())
}

/// Asks cargo to rerun this script when `path` changes; only for files that exist (a missing one
/// would rerun it on every build).
fn watch(path: Option<String>) {
    if let Some(path) = path.filter(|p| std::path::Path::new(p).exists()) {
        println!("cargo:rerun-if-changed={path}");
    }
}

/// Records the git commit for meta.json; reruns when HEAD or its branch moves.
fn record_git_commit() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".to_string());
    println!("cargo:rustc-env=RELCE_GPU_GIT_COMMIT={commit}");
    watch(git(&["rev-parse", "--git-path", "HEAD"]));
    if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
        watch(git(&["rev-parse", "--git-path", &branch]));
    }
    watch(git(&["rev-parse", "--git-path", "packed-refs"]));
}

fn main() {
    link_mujoco();
    record_git_commit();
}
