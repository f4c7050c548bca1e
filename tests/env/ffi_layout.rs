//! The Rust transcription of MuJoCo's structs against the C header: a C program compiled against
//! `/usr/include/mujoco` prints `sizeof` and every field's `offsetof`, which must equal Rust's.

use std::fmt::Write as _;
use std::process::Command;

use relce_gpu::env::{MUJOCO_INCLUDE_DIR, MUJOCO_VERSION, c_layout, mujoco_version};

#[test]
fn struct_layouts_match_the_c_header() {
    let layout = c_layout();
    let mut c = String::from("#include <stdio.h>\n#include <stddef.h>\n#include <mujoco/mujoco.h>\nint main(void) {\n");
    for s in &layout {
        writeln!(c, "  printf(\"{0} sizeof %zu\\n\", sizeof({0}));", s.name).unwrap();
        for (field, _) in s.fields {
            writeln!(c, "  printf(\"{0} {1} %zu\\n\", offsetof({0}, {1}));", s.name, field).unwrap();
        }
    }
    c.push_str("  return 0;\n}\n");

    let dir = std::env::temp_dir().join(format!("relce-ffi-layout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (src, exe) = (dir.join("layout.c"), dir.join("layout"));
    std::fs::write(&src, c).unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let compiled = Command::new(&cc)
        .arg(format!("-I{MUJOCO_INCLUDE_DIR}"))
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("should run the C compiler `{cc}` (set CC to another): {e}"));
    assert!(compiled.status.success(), "C compile failed:\n{}", String::from_utf8_lossy(&compiled.stderr));
    let run = Command::new(&exe).output().expect("should run the layout program");
    let _ = std::fs::remove_dir_all(&dir);
    let text = String::from_utf8(run.stdout).unwrap();

    let mut lines = text.lines();
    let mut checked = 0;
    for s in &layout {
        let want = format!("{} sizeof {}", s.name, s.size);
        assert_eq!(lines.next(), Some(want.as_str()), "sizeof({}): C vs Rust", s.name);
        for (field, offset) in s.fields {
            let want = format!("{} {} {}", s.name, field, offset);
            assert_eq!(lines.next(), Some(want.as_str()), "offsetof({}, {field}): C vs Rust", s.name);
            checked += 1;
        }
    }
    assert!(checked > 450, "should check every transcribed field, checked {checked}");
}

#[test]
fn linked_library_is_mujoco_2_2_2() {
    assert_eq!(mujoco_version(), MUJOCO_VERSION);
    assert_eq!(MUJOCO_VERSION, 222);
}
