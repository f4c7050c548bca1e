//! No-GPU checks of `shaders/` and the registry, plus adapter selection.

use std::path::PathBuf;

use relce_gpu::Error;
use relce_gpu::compute::shaders::{Access, COMMON, Entry, FILES, InstancesParams};
use relce_gpu::compute::{Device, DeviceChoice};

fn shader_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

fn parse(name: &str, src: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let module =
        naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{}", e.emit_to_string_with_path(src, name)));
    let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}", e.emit_to_string_with_path(src, name)));
    (module, info)
}

#[test]
fn every_shader_parses_and_validates() {
    let mut seen = 0;
    for entry in std::fs::read_dir(shader_dir()).expect("shaders/ should exist") {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            // Kernel files are compiled behind common.wgsl; common.wgsl must also stand alone.
            let file = std::fs::read_to_string(&path).unwrap();
            let is_common = path.file_name().is_some_and(|n| n == "common.wgsl");
            let src = if is_common { file } else { format!("{COMMON}{file}") };
            parse(&path.display().to_string(), &src);
            seen += 1;
        }
    }
    assert!(seen > FILES.len(), "found {seen} .wgsl files (the kernel files and common.wgsl)");
}

#[test]
fn every_shader_file_is_registered_and_embedded_as_on_disk() {
    for entry in std::fs::read_dir(shader_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            let name = path.file_name().unwrap().to_str().unwrap();
            if name == "common.wgsl" {
                continue;
            }
            let file = FILES
                .iter()
                .find(|f| f.name == name)
                .unwrap_or_else(|| panic!("shaders/{name} is not in the registry (shaders.rs FILES)"));
            assert_eq!(file.source, format!("{COMMON}{}", std::fs::read_to_string(&path).unwrap()));
        }
    }
}

/// For every registry entry: the entry point exists, binding 0 is the named params struct with the
/// Rust struct's size (a multiple of 16), and every storage binding the shader uses has the
/// registry's access mode; an instanced entry binds the `Instances` uniform after its outputs.
#[test]
fn registry_matches_shader_interfaces() {
    for entry in Entry::ALL {
        let spec = entry.spec();
        assert_eq!(
            spec.params_size % 16,
            0,
            "{entry:?}: params struct {} is {} bytes, not a multiple of 16",
            spec.params_struct,
            spec.params_size
        );
        let file = &FILES[spec.file];
        let (module, info) = parse(file.name, file.source);
        let ep_index = module
            .entry_points
            .iter()
            .position(|ep| ep.name == spec.entry_point)
            .unwrap_or_else(|| panic!("{}: no entry point `{}`", file.name, spec.entry_point));
        let ep_info = info.get_entry_point(ep_index);
        let mut used = Vec::new();
        let mut instances = false;
        for (handle, var) in module.global_variables.iter() {
            let Some(binding) = &var.binding else {
                continue;
            };
            if ep_info[handle].is_empty() {
                continue;
            }
            assert_eq!(binding.group, 0, "{}: {:?} not in group 0", file.name, var.name);
            used.push(binding.binding);
            if binding.binding == 0 {
                let ty = &module.types[var.ty];
                assert_eq!(
                    ty.name.as_deref(),
                    Some(spec.params_struct),
                    "{}/{}: binding 0 type",
                    file.name,
                    spec.entry_point
                );
                let size = ty.inner.size(module.to_ctx()) as usize;
                assert_eq!(
                    size, spec.params_size,
                    "{}/{}: WGSL {} is {size} bytes, Rust twin {} bytes",
                    file.name, spec.entry_point, spec.params_struct, spec.params_size
                );
                continue;
            }
            if entry.instanced() && binding.binding as usize == spec.bindings.len() + 1 {
                let ty = &module.types[var.ty];
                assert_eq!(ty.name.as_deref(), Some("Instances"), "{entry:?}: the binding after the outputs");
                assert!(matches!(var.space, naga::AddressSpace::Uniform), "{entry:?}: Instances is a uniform");
                let size = ty.inner.size(module.to_ctx()) as usize;
                assert_eq!(size, std::mem::size_of::<InstancesParams>(), "{entry:?}: Instances size");
                instances = true;
                continue;
            }
            let access = spec.bindings.get(binding.binding as usize - 1).unwrap_or_else(|| {
                panic!(
                    "{}/{}: binding {} beyond the registry's {} storage bindings",
                    file.name,
                    spec.entry_point,
                    binding.binding,
                    spec.bindings.len()
                )
            });
            let shader_access = match var.space {
                naga::AddressSpace::Storage { access } => {
                    if access.contains(naga::StorageAccess::STORE) {
                        Access::ReadWrite
                    } else {
                        Access::Read
                    }
                }
                other => panic!("{}: binding {} is {other:?}", file.name, binding.binding),
            };
            assert_eq!(
                *access, shader_access,
                "{}/{}: binding {} ({:?})",
                file.name, spec.entry_point, binding.binding, var.name
            );
        }
        // Inputs first, then outputs (shaders/README.md).
        let first_write = spec.bindings.iter().position(|a| *a == Access::ReadWrite);
        if let Some(w) = first_write {
            assert!(
                spec.bindings[w..].iter().all(|a| *a == Access::ReadWrite),
                "{entry:?}: read-only binding after an output"
            );
        }
        assert!(!used.is_empty(), "{entry:?} uses no bindings");
        assert_eq!(instances, entry.instanced(), "{entry:?}: an instanced entry binds Instances, no other does");
    }
}

#[test]
fn software_device_opens_lavapipe() {
    let Some(d) = super::open(DeviceChoice::Software) else { return };
    let info = d.info();
    assert_eq!(info.backend, "wgpu");
    assert!(info.software, "{info:?}");
    assert_eq!(info.api, "Vulkan");
    assert!(info.adapter.contains("llvmpipe"), "{info:?}");
    eprintln!("{info}");
}

#[test]
fn gpu_choice_without_hardware_is_a_clear_error() {
    match Device::new(DeviceChoice::Gpu) {
        Ok(d) => assert!(!d.info().software, "gpu choice gave a software adapter: {}", d.info()),
        Err(Error::Device(msg)) => {
            assert!(msg.contains("no hardware GPU adapter") || msg.contains("no GPU adapter"), "{msg}");
            assert!(msg.contains("--device"), "{msg}");
            eprintln!("{msg}");
        }
        Err(other) => panic!("expected Error::Device, got {other}"),
    }
}

/// `relce-gpu bench kernels` on one small case with `--device choice` (and `env`): its stderr.
fn device_lines(choice: &str, env: &[(&str, &str)]) -> Vec<String> {
    let out = crate::runs::bin()
        .args(["bench", "kernels", "--filter", "dispatch", "--seconds", "0.01", "--device", choice])
        .envs(env.iter().copied())
        .output()
        .expect("should start relce-gpu");
    crate::runs::assert_exit(&out, 0);
    crate::runs::stderr(&out).lines().filter(|l| l.starts_with("device: ")).map(str::to_string).collect()
}

#[test]
fn jobs_print_the_device_they_run_on() {
    let cpu = device_lines("cpu", &[]);
    assert_eq!(cpu.len(), 1, "{cpu:?}");
    assert!(cpu[0].starts_with("device: cpu (native f32, faer gemm on "), "{cpu:?}");
    if super::open(DeviceChoice::Software).is_some() {
        let sw = device_lines("software", &[]);
        assert_eq!(sw.len(), 1, "{sw:?}");
        assert!(sw[0].starts_with("device: software (llvmpipe"), "{sw:?}");
        assert!(sw[0].contains(", Vulkan, driver "), "{sw:?}");
    }
}

#[test]
fn auto_says_why_it_fell_back_to_the_cpu_backend() {
    // No Vulkan driver at all: the loader finds no ICD.
    let none = device_lines(
        "auto",
        &[("VK_ICD_FILENAMES", "/nonexistent/icd.json"), ("VK_DRIVER_FILES", "/nonexistent/icd.json")],
    );
    assert_eq!(none.len(), 2, "{none:?}");
    assert!(none[0].starts_with("device: cpu ("), "{none:?}");
    assert!(none[1].starts_with("device: auto fell back to the cpu backend: no GPU adapter found"), "{none:?}");
    // This machine: a hardware GPU, or the fallback naming the software adapter it found.
    let here = device_lines("auto", &[]);
    match here.as_slice() {
        [gpu] => assert!(gpu.starts_with("device: gpu ("), "{here:?}"),
        [cpu, why] => {
            assert!(cpu.starts_with("device: cpu ("), "{here:?}");
            assert!(why.starts_with("device: auto fell back to the cpu backend: no "), "{here:?}");
        }
        _ => panic!("expected one or two device lines: {here:?}"),
    }
}

/// The GRU kernels' workgroup arrays are sized by `MAX_H`, which the builder's limit must equal.
#[test]
fn gru_max_hidden_matches_the_shader() {
    let source = std::fs::read_to_string(shader_dir().join("gru.wgsl")).unwrap();
    let line = format!("const MAX_H: u32 = {}u;", relce_gpu::compute::kernel::GRU_MAX_HIDDEN);
    assert!(source.contains(&line), "shaders/gru.wgsl should declare `{line}`");
}
