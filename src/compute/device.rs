//! The device front end: the tensor table (label, shape, dtype), device selection, host reads and
//! writes, and compiled programs. It owns no math; it validates, then hands lowered kernels to a
//! `Backend` (`backend.rs`: `cpu.rs` or `wgpu_backend.rs`).

use std::fmt;

use serde::{Deserialize, Serialize};

use super::backend::Backend;
use super::kernel::{BufferId, Kernel};
use super::program::ProgramBuilder;
use crate::{Error, Result};

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum DType {
    F32,
    U32,
}

/// A handle to a tensor of one `Device`. Cheap to copy; shapes live in the device's table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Tensor(pub(crate) BufferId);

impl Tensor {
    /// The tensor's index in its device's table (what lowered `Kernel`s refer to).
    pub fn id(self) -> BufferId {
        self.0
    }
}

/// What the device table knows about a tensor.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub label: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl TensorInfo {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The user's device choice (`--device`, or `device` in a config).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// A hardware GPU adapter if one exists, else the native CPU backend.
    #[default]
    Auto,
    /// A hardware GPU adapter; an error when only a software adapter exists.
    Gpu,
    /// wgpu's fallback adapter (Vulkan lavapipe): for testing the shaders.
    Software,
    /// The native CPU backend.
    Cpu,
}

impl DeviceChoice {
    pub const ALL: [DeviceChoice; 4] =
        [DeviceChoice::Auto, DeviceChoice::Gpu, DeviceChoice::Software, DeviceChoice::Cpu];

    /// The config and command-line spelling (`auto`, `gpu`, `software`, `cpu`).
    pub fn as_str(self) -> &'static str {
        match self {
            DeviceChoice::Auto => "auto",
            DeviceChoice::Gpu => "gpu",
            DeviceChoice::Software => "software",
            DeviceChoice::Cpu => "cpu",
        }
    }
}

impl std::str::FromStr for DeviceChoice {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        DeviceChoice::ALL
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| Error::Input(format!("unknown device `{s}`: expected one of auto, gpu, software, cpu")))
    }
}

/// Where the math runs, for logs and run metadata.
#[derive(Clone, Debug, Serialize)]
pub struct BackendInfo {
    /// `cpu` or `wgpu`.
    pub backend: String,
    /// Adapter name (e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`), or the CPU's thread count.
    pub adapter: String,
    /// The graphics API wgpu uses (`Vulkan`), empty for cpu.
    pub api: String,
    /// Driver name and version.
    pub driver: String,
    /// Whether this is a software rasteriser (lavapipe) rather than a hardware GPU.
    pub software: bool,
}

/// `cpu (native f32, …)`, `software (llvmpipe …, Vulkan, driver …)` or `gpu (NVIDIA …, Vulkan, driver …)`.
impl fmt::Display for BackendInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.backend == "wgpu" {
            let kind = if self.software { "software" } else { "gpu" };
            write!(f, "{kind} ({}, {}, driver {})", self.adapter, self.api, self.driver)
        } else {
            write!(f, "{} ({})", self.backend, self.adapter)
        }
    }
}

/// Prints the device line every job starts with, on stderr: `device: <info>`, then, when `--device
/// auto` fell back to the cpu backend, `device: auto fell back to the cpu backend: <why>`.
pub fn announce(info: &BackendInfo, fallback: Option<&str>) {
    eprintln!("device: {info}");
    if let Some(why) = fallback {
        eprintln!("device: auto fell back to the cpu backend: {why}");
    }
}

/// The time one kernel of one program took over the profiled runs.
#[derive(Clone, Debug, Serialize)]
pub struct KernelTime {
    pub program: String,
    /// The kernel's kind and sizes (`Kernel::summary`).
    pub kernel: String,
    pub runs: u64,
    pub seconds: f64,
}

/// A compiled program: a recorded list of kernels that runs as one unit.
#[derive(Debug)]
pub struct Program {
    index: usize,
    device_id: usize,
    label: String,
    kernels: usize,
}

impl Program {
    pub fn label(&self) -> &str {
        &self.label
    }

    /// How many kernels (dispatches on wgpu) one run executes.
    pub fn kernel_count(&self) -> usize {
        self.kernels
    }
}

/// A compute device: the tensor table and a backend.
pub struct Device {
    backend: Box<dyn Backend + Send>,
    tensors: Vec<TensorInfo>,
    device_id: usize,
    /// Whether this is a member of a device shared by a group's seeds (`Device::group`).
    shared: bool,
    /// Why `DeviceChoice::Auto` opened the cpu backend (no usable hardware GPU adapter).
    fallback: Option<String>,
}

impl fmt::Debug for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Device({})", self.backend.info())
    }
}

static NEXT_DEVICE_ID: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

impl Device {
    /// Opens the device the user chose (see `DeviceChoice`).
    pub fn new(choice: DeviceChoice) -> Result<Device> {
        let mut fallback = None;
        let backend: Box<dyn Backend + Send> = match choice {
            DeviceChoice::Cpu => Box::new(super::cpu::CpuBackend::new()),
            DeviceChoice::Software => Box::new(super::wgpu_backend::WgpuBackend::new(true)?),
            DeviceChoice::Gpu => Box::new(super::wgpu_backend::WgpuBackend::new(false)?),
            DeviceChoice::Auto => match super::wgpu_backend::WgpuBackend::new(false) {
                Ok(gpu) => Box::new(gpu),
                Err(e) => {
                    fallback = Some(match e {
                        Error::Device(why) => why,
                        other => other.to_string(),
                    });
                    Box::new(super::cpu::CpuBackend::new())
                }
            },
        };
        Ok(Device::with_backend(backend, fallback))
    }

    /// Devices for the `count` seeds of a group: on wgpu, the members of one shared device (one
    /// submission per step for every seed, `shared.rs`); on the cpu backend, a device of its own each.
    pub fn group(choice: DeviceChoice, count: usize) -> Result<Vec<Device>> {
        let software = match choice {
            DeviceChoice::Cpu => None,
            DeviceChoice::Software => Some(true),
            DeviceChoice::Gpu | DeviceChoice::Auto => Some(false),
        };
        let own = || (0..count).map(|_| Device::new(choice)).collect();
        let Some(software) = software.filter(|_| count > 1) else { return own() };
        match super::shared::open(software, count) {
            Ok(members) => Ok(members
                .into_iter()
                .map(|m| Device { shared: true, ..Device::with_backend(Box::new(m), None) })
                .collect()),
            // No hardware adapter: each seed falls back to a cpu device of its own, saying why.
            Err(_) if choice == DeviceChoice::Auto => own(),
            Err(e) => Err(e),
        }
    }

    fn with_backend(backend: Box<dyn Backend + Send>, fallback: Option<String>) -> Device {
        let device_id = NEXT_DEVICE_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Device { backend, tensors: Vec::new(), device_id, shared: false, fallback }
    }

    /// Whether this device is one seed's share of a device (`Device::group`): its `run` waits for
    /// the other seeds' runs, so every seed must keep running (none may wait for another's turn).
    pub fn is_shared(&self) -> bool {
        self.shared
    }

    pub fn info(&self) -> BackendInfo {
        self.backend.info()
    }

    /// Prints this device's line (see [`announce`]).
    pub fn announce(&self) {
        announce(&self.info(), self.fallback.as_deref());
    }

    fn new_tensor(&mut self, label: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        let info = TensorInfo { label: label.to_string(), shape: shape.to_vec(), dtype };
        if info.is_empty() {
            return Err(Error::Tensor { label: label.into(), detail: format!("shape {shape:?} has no elements") });
        }
        if info.len() > u32::MAX as usize {
            return Err(Error::Tensor {
                label: label.into(), detail: format!("shape {shape:?} exceeds 2³² elements")
            });
        }
        let id = self.tensors.len() as BufferId;
        self.backend.create(id, &info)?;
        self.tensors.push(info);
        Ok(Tensor(id))
    }

    /// A zero-filled f32 tensor.
    pub fn tensor(&mut self, label: &str, shape: &[usize]) -> Result<Tensor> {
        self.new_tensor(label, shape, DType::F32)
    }

    /// A zero-filled u32 tensor (indices, counters).
    pub fn tensor_u32(&mut self, label: &str, shape: &[usize]) -> Result<Tensor> {
        self.new_tensor(label, shape, DType::U32)
    }

    /// An f32 tensor holding `data`.
    pub fn tensor_from(&mut self, label: &str, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        let t = self.tensor(label, shape)?;
        self.write(t, data)?;
        Ok(t)
    }

    pub fn tensor_info(&self, t: Tensor) -> &TensorInfo {
        &self.tensors[t.id() as usize]
    }

    fn check_dtype(&self, t: Tensor, dtype: DType) -> Result<&TensorInfo> {
        let info = self.tensors.get(t.id() as usize).ok_or_else(|| Error::Tensor {
            label: format!("#{}", t.id()),
            detail: "tensor does not belong to this device".into(),
        })?;
        if info.dtype != dtype {
            return Err(Error::Tensor {
                label: info.label.clone(),
                detail: format!("is {:?}, accessed as {dtype:?}", info.dtype),
            });
        }
        Ok(info)
    }

    /// Overwrites a whole f32 tensor.
    pub fn write(&mut self, t: Tensor, data: &[f32]) -> Result<()> {
        self.write_at(t, 0, data)
    }

    /// Writes f32 values starting at element `offset` (e.g. a chunk of new replay rows).
    pub fn write_at(&mut self, t: Tensor, offset: usize, data: &[f32]) -> Result<()> {
        let info = self.check_dtype(t, DType::F32)?;
        check_range(info, offset, data.len())?;
        self.backend.write(t.id(), offset, bytemuck::cast_slice(data))
    }

    /// Overwrites a whole u32 tensor.
    pub fn write_u32(&mut self, t: Tensor, data: &[u32]) -> Result<()> {
        let info = self.check_dtype(t, DType::U32)?;
        check_range(info, 0, data.len())?;
        if data.len() != info.len() {
            return Err(Error::Tensor {
                label: info.label.clone(),
                detail: format!("write of {} values into {} elements", data.len(), info.len()),
            });
        }
        self.backend.write(t.id(), 0, data)
    }

    /// Reads an f32 tensor back (waits for queued work).
    pub fn read(&mut self, t: Tensor) -> Result<Vec<f32>> {
        self.check_dtype(t, DType::F32)?;
        Ok(bytemuck::cast_slice(&self.backend.read(t.id())?).to_vec())
    }

    /// Reads a u32 tensor back.
    pub fn read_u32(&mut self, t: Tensor) -> Result<Vec<u32>> {
        self.check_dtype(t, DType::U32)?;
        self.backend.read(t.id())
    }

    /// Starts recording a program.
    pub fn builder(&self, label: &str) -> ProgramBuilder<'_> {
        ProgramBuilder::new(label, &self.tensors)
    }

    /// Compiles recorded kernels once: on wgpu this builds pipelines, bind groups and parameter buffers.
    pub fn compile(&mut self, label: &str, kernels: Vec<Kernel>) -> Result<Program> {
        let index = self.backend.compile(label, &kernels, &self.tensors)?;
        Ok(Program { index, device_id: self.device_id, label: label.to_string(), kernels: kernels.len() })
    }

    /// Records and compiles in one call: `device.program("sac.update", |b| { b.fill(..)?; Ok(()) })`.
    pub fn program(
        &mut self,
        label: &str,
        record: impl FnOnce(&mut ProgramBuilder<'_>) -> Result<()>,
    ) -> Result<Program> {
        let mut builder = self.builder(label);
        record(&mut builder)?;
        let kernels = builder.finish();
        self.compile(label, kernels)
    }

    /// Queues one run of a program; nothing is read back.
    pub fn run(&mut self, program: &Program) -> Result<()> {
        if program.device_id != self.device_id {
            return Err(Error::Input(format!("program `{}` was compiled for another device", program.label)));
        }
        self.backend.run(program.index)
    }

    /// Waits for all queued work (for benchmarks; reads already wait).
    pub fn sync(&mut self) -> Result<()> {
        self.backend.sync()
    }

    /// Starts timing every kernel (see `Backend::start_profile`).
    pub fn start_profile(&mut self) -> Result<()> {
        self.backend.start_profile()
    }

    /// Time per kernel since `start_profile`.
    pub fn profile(&self) -> Vec<KernelTime> {
        self.backend.profile()
    }
}

fn check_range(info: &TensorInfo, offset: usize, len: usize) -> Result<()> {
    if offset + len > info.len() {
        return Err(Error::Tensor {
            label: info.label.clone(),
            detail: format!(
                "write of {len} values at offset {offset} overruns shape {:?} ({} elements)",
                info.shape,
                info.len()
            ),
        });
    }
    Ok(())
}
