//! The wgpu backend: adapter selection, one storage buffer per tensor, programs compiled once into
//! pipelines + bind groups + params uniforms, and one submission per run. What each kernel computes
//! lives in `shaders/` (registered in `shaders.rs`); this file only moves objects around and must
//! not allocate anything on the device in `run`.
//!
//! Ordering: every kernel of a program is one dispatch in a single compute pass. wgpu tracks each
//! dispatch's bindings and inserts a pipeline barrier before a dispatch whenever a buffer it uses
//! was written by an earlier one (on Vulkan only read-only uses are "ordered"; `read_write`
//! storage is exclusive, so wgpu-core's `skip_barrier` never skips it), which is what dependent
//! kernels need. The tests check dependent chains against the CPU backend.
//!
//! Instances (`shared.rs`, the device a seed group's seeds share): a backend opened for N instances
//! keeps N copies of every tensor in one buffer, instance i's at offset i·stride (the stride
//! rounded up to the adapter's storage offset alignment), and compiles each program for one
//! instance, its bindings that instance's ranges; `submit` records the programs of several
//! instances into one pass and one submission. A backend of one instance is the plain backend.
//!
//! Profiling (`bench … --profile`, adapters with timestamp queries): each dispatch then runs in a
//! compute pass of its own that writes a timestamp at its start and end, and each run waits for its
//! timestamps (a program's query sets and their buffers are created at its first profiled run); so a
//! profiled run is slower than a plain one, and the times are per kernel.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use super::backend::Backend;
use super::device::{BackendInfo, TensorInfo};
use super::kernel::{BufferId, Kernel};
use super::shaders::{self, Access, Entry, InstancesParams, Launch, MAX_GROUPS, Slot, Tuning};
use crate::{Error, Result};

/// Tensors are padded to this many bytes so vector views of a buffer cover every element.
const BUFFER_ALIGN: u64 = 16;

/// A recorded dispatch: everything was created at compile time.
struct Dispatch {
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    groups: [u32; 3],
    /// Kept alive for the bind group: the params, and the `Instances` uniform of a dispatch over
    /// several copies.
    _params: wgpu::Buffer,
    _instances: Option<wgpu::Buffer>,
}

struct CompiledProgram {
    label: String,
    dispatches: Vec<Dispatch>,
    /// `Kernel::summary` of each dispatch, for the profile.
    summaries: Vec<String>,
}

/// One copy of a tensor in its buffer: `len` 32-bit words padded to `size` bytes, copy i at byte
/// i · `stride`.
#[derive(Clone, Copy)]
struct Slice {
    len: usize,
    size: u64,
    stride: u64,
}

impl Slice {
    /// The bytes from the start of one copy to the end of the `count`-th from it.
    fn span(&self, count: usize) -> u64 {
        (count as u64 - 1) * self.stride + self.size
    }
}

/// Timestamps per query set: two per dispatch.
const QUERIES_PER_SET: u32 = wgpu::QUERY_SET_MAX_QUERIES;

/// The timestamps of one program's profiled runs: its query sets (two queries per dispatch), the
/// buffer they resolve into and its readable copy, and the time of each dispatch so far.
struct ProgramTimes {
    sets: Vec<wgpu::QuerySet>,
    resolved: wgpu::Buffer,
    readback: wgpu::Buffer,
    runs: u64,
    nanoseconds: Vec<f64>,
}

/// Pipelines are shared by every program: one per (entry, override constants).
type PipelineKey = (Entry, Vec<(&'static str, u32)>);

pub(crate) struct WgpuBackend {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: BackendInfo,
    limits: wgpu::Limits,
    tuning: Tuning,
    buffers: Vec<wgpu::Buffer>,
    /// Copies of every tensor (one per seed of a shared device, else 1).
    instances: usize,
    /// Where each tensor's copies lie in its buffer.
    slices: Vec<Slice>,
    labels: Vec<String>,
    dummy_read: wgpu::Buffer,
    dummy_write: wgpu::Buffer,
    /// The `Instances` uniform of a dispatch over one copy (count 1, zero strides).
    one_copy: wgpu::Buffer,
    modules: HashMap<usize, wgpu::ShaderModule>,
    layouts: HashMap<Entry, (wgpu::BindGroupLayout, wgpu::PipelineLayout)>,
    pipelines: HashMap<PipelineKey, wgpu::ComputePipeline>,
    programs: Vec<CompiledProgram>,
    /// Readback buffers by size.
    staging: HashMap<u64, wgpu::Buffer>,
    /// Errors no error scope caught (reported by the next call that checks).
    uncaptured: Arc<Mutex<Vec<String>>>,
    /// Whether the device was opened with timestamp queries (the adapter offers them).
    timestamps: bool,
    /// While profiling: per program index, its timestamps (created at its first profiled run).
    profile: Option<Vec<Option<ProgramTimes>>>,
}

/// Names the packages that provide Vulkan on Debian/Ubuntu.
const VULKAN_HINT: &str =
    "install the Vulkan loader and Mesa's drivers (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1`)";

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("`{}` ({:?}, {:?})", info.name, info.device_type, info.backend)
}

impl WgpuBackend {
    /// Opens the software adapter (lavapipe) when `software`, else a hardware GPU adapter.
    pub(crate) fn new(software: bool) -> Result<Self> {
        Self::with_instances(software, 1)
    }

    /// [`WgpuBackend::new`] holding `instances` copies of every tensor (see the module doc).
    pub(crate) fn with_instances(software: bool, instances: usize) -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = if software {
            pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::None,
                force_fallback_adapter: true,
                compatible_surface: None,
                apply_limit_buckets: false,
            }))
            .map_err(|e| {
                Error::Device(format!(
                    "no software (fallback) Vulkan adapter found ({e}); {VULKAN_HINT}, or use --device cpu"
                ))
            })?
        } else {
            let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
            if adapters.is_empty() {
                return Err(Error::Device(format!(
                    "no GPU adapter found (no Vulkan driver answered); {VULKAN_HINT}, or use --device cpu"
                )));
            }
            let rank = |t: wgpu::DeviceType| match t {
                wgpu::DeviceType::DiscreteGpu => 0,
                wgpu::DeviceType::IntegratedGpu => 1,
                wgpu::DeviceType::VirtualGpu => 2,
                wgpu::DeviceType::Other => 3,
                wgpu::DeviceType::Cpu => 4,
            };
            let best = adapters
                .into_iter()
                .filter(|a| a.get_info().device_type != wgpu::DeviceType::Cpu)
                .min_by_key(|a| rank(a.get_info().device_type));
            match best {
                Some(a) => a,
                None => {
                    let found: Vec<String> = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
                        .iter()
                        .map(|a| describe(&a.get_info()))
                        .collect();
                    return Err(Error::Device(format!(
                        "no hardware GPU adapter found (only {}); install the GPU's Vulkan driver, or use --device software|cpu",
                        found.join(", ")
                    )));
                }
            }
        };
        let ainfo = adapter.get_info();
        let limits = adapter.limits();
        let timestamps = adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("relce-gpu"),
            required_features: if timestamps { wgpu::Features::TIMESTAMP_QUERY } else { wgpu::Features::empty() },
            // The adapter's own limits: lavapipe offers 32 storage buffers per stage, the default is 8.
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device(format!("adapter {}: request_device failed: {e}", describe(&ainfo))))?;
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = Arc::clone(&uncaptured);
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().expect("error sink should not be poisoned").push(e.to_string());
        }));
        let is_software = ainfo.device_type == wgpu::DeviceType::Cpu;
        let info = BackendInfo {
            backend: "wgpu".into(),
            adapter: ainfo.name.clone(),
            api: format!("{:?}", ainfo.backend),
            driver: format!("{} {}", ainfo.driver, ainfo.driver_info).trim().to_string(),
            software: is_software,
        };
        let dummy = |label: &str| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: BUFFER_ALIGN,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            })
        };
        let one_copy = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("instances.one_copy"),
            contents: bytemuck::bytes_of(&InstancesParams { count: 1, _pad: [0; 3], strides: [0; 16] }),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let dummy_read = dummy("dummy.absent_input");
        let dummy_write = dummy("dummy.absent_output");
        let mut tuning = if is_software { Tuning::software() } else { Tuning::hardware() };
        // Tuning knob: RELCE_WGPU_MATMUL_WG=<x>x<y> overrides the matmul workgroup shape.
        if let Some((x, y)) = std::env::var("RELCE_WGPU_MATMUL_WG").ok().and_then(|v| {
            let (x, y) = v.split_once('x')?;
            Some((x.parse().ok()?, y.parse().ok()?))
        }) {
            tuning.matmul_wg = (x, y);
        }
        Ok(WgpuBackend {
            tuning,
            device,
            queue,
            info,
            limits,
            buffers: Vec::new(),
            instances: instances.max(1),
            slices: Vec::new(),
            labels: Vec::new(),
            dummy_read,
            dummy_write,
            one_copy,
            modules: HashMap::new(),
            layouts: HashMap::new(),
            pipelines: HashMap::new(),
            programs: Vec::new(),
            staging: HashMap::new(),
            uncaptured,
            timestamps,
            profile: None,
        })
    }

    /// Runs `f` inside validation and out-of-memory error scopes; any error becomes `Error::Gpu`
    /// prefixed with `what`.
    fn scoped<T>(&mut self, what: &str, f: impl FnOnce(&mut Self) -> Result<T>) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f(self);
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        if let Some(e) = v.or(o) {
            return Err(Error::Gpu(format!("{what}: {e}")));
        }
        self.check_uncaptured(what)?;
        out
    }

    fn check_uncaptured(&self, what: &str) -> Result<()> {
        let mut errors = self.uncaptured.lock().expect("error sink should not be poisoned");
        if errors.is_empty() {
            return Ok(());
        }
        let all = std::mem::take(&mut *errors).join("; ");
        Err(Error::Gpu(format!("{what}: {all}")))
    }

    fn layout(&mut self, entry: Entry) -> &(wgpu::BindGroupLayout, wgpu::PipelineLayout) {
        let device = &self.device;
        self.layouts.entry(entry).or_insert_with(|| {
            let spec = entry.spec();
            let label = format!("{}.layout", spec.entry_point);
            let mut entries = vec![wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: wgpu::BufferSize::new(spec.params_size as u64),
                },
                count: None,
            }];
            for (i, access) in spec.bindings.iter().enumerate() {
                entries.push(wgpu::BindGroupLayoutEntry {
                    binding: i as u32 + 1,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { read_only: *access == Access::Read },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                });
            }
            if entry.instanced() {
                entries.push(wgpu::BindGroupLayoutEntry {
                    binding: spec.bindings.len() as u32 + 1,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: wgpu::BufferSize::new(std::mem::size_of::<InstancesParams>() as u64),
                    },
                    count: None,
                });
            }
            let bgl = device
                .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(&label), entries: &entries });
            let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(&label),
                bind_group_layouts: &[Some(&bgl)],
                immediate_size: 0,
            });
            (bgl, pl)
        })
    }

    fn pipeline(&mut self, entry: Entry, constants: &[(&'static str, u32)]) -> wgpu::ComputePipeline {
        let key = (entry, constants.to_vec());
        if let Some(p) = self.pipelines.get(&key) {
            return p.clone();
        }
        let spec = entry.spec();
        let file = &shaders::FILES[spec.file];
        let device = self.device.clone();
        let module = self
            .modules
            .entry(spec.file)
            .or_insert_with(|| {
                // Checked (bounds-clamped) modules: turning the checks off measured no faster on lavapipe.
                device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(file.name),
                    source: wgpu::ShaderSource::Wgsl(file.source.into()),
                })
            })
            .clone();
        let layout = self.layout(entry).1.clone();
        let overrides: Vec<(&str, f64)> = constants.iter().map(|&(k, v)| (k, f64::from(v))).collect();
        let label = format!(
            "{}/{}{}",
            file.name,
            spec.entry_point,
            constants.iter().map(|(k, v)| format!("[{k}={v}]")).collect::<String>()
        );
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&label),
            layout: Some(&layout),
            module: &module,
            entry_point: Some(spec.entry_point),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &overrides,
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        self.pipelines.insert(key, pipeline.clone());
        pipeline
    }

    /// The dispatch of `launch` over copies `first .. first + count` of its tensors (one copy: the
    /// plain dispatch of that copy).
    fn dispatch(&mut self, program: &str, index: usize, launch: &Launch, first: usize, count: usize) -> Dispatch {
        let spec = launch.entry.spec();
        let name = format!("{program}/{}#{index}", spec.entry_point);
        let mut constants = launch.constants.clone();
        if count > 1 {
            constants.push(("COPIES", 1));
        }
        let pipeline = self.pipeline(launch.entry, &constants);
        let bgl = self.layout(launch.entry).0.clone();
        let params = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(&format!("{name}.params")),
            contents: &launch.params,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let mut copies = InstancesParams { count: count as u32, _pad: [0; 3], strides: [0; 16] };
        let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() }];
        for (i, slot) in launch.slots.iter().enumerate() {
            let resource = match *slot {
                Slot::Tensor(id) => {
                    let slice = self.slices[id as usize];
                    copies.strides[i] = (slice.stride / 4) as u32;
                    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &self.buffers[id as usize],
                        offset: first as u64 * slice.stride,
                        size: wgpu::BufferSize::new(slice.span(count)),
                    })
                }
                Slot::DummyRead => self.dummy_read.as_entire_binding(),
                Slot::DummyWrite => self.dummy_write.as_entire_binding(),
            };
            entries.push(wgpu::BindGroupEntry { binding: i as u32 + 1, resource });
        }
        let mut groups = launch.groups;
        let instances = (count > 1).then(|| {
            groups[2] = (groups[2] * count as u32).min(MAX_GROUPS);
            self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(&format!("{name}.instances")),
                contents: bytemuck::bytes_of(&copies),
                usage: wgpu::BufferUsages::UNIFORM,
            })
        });
        if launch.entry.instanced() {
            let table = instances.as_ref().unwrap_or(&self.one_copy);
            entries.push(wgpu::BindGroupEntry {
                binding: spec.bindings.len() as u32 + 1,
                resource: table.as_entire_binding(),
            });
        }
        let bind_group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&format!("{name}.bind_group")),
            layout: &bgl,
            entries: &entries,
        });
        Dispatch { pipeline, bind_group, groups, _params: params, _instances: instances }
    }

    fn wait(&self, what: &str) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("{what}: waiting for the device failed: {e}")))?;
        Ok(())
    }

    /// Maps `buffer` (a MAP_READ copy the queue has been told to fill), waits for it, and returns
    /// `f` of its bytes.
    fn mapped<T>(&self, buffer: &wgpu::Buffer, what: &str, f: impl FnOnce(&[u8]) -> T) -> Result<T> {
        let (tx, rx) = std::sync::mpsc::channel();
        buffer.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.wait(what)?;
        rx.recv()
            .map_err(|_| Error::Gpu(format!("{what}: the map callback never ran")))?
            .map_err(|e| Error::Gpu(format!("{what}: mapping failed: {e}")))?;
        let out = {
            let view = buffer.get_mapped_range(..).map_err(|e| Error::Gpu(format!("{what}: {e}")))?;
            f(&view)
        };
        buffer.unmap();
        Ok(out)
    }

    /// One run of a program with a timestamp at the start and end of every dispatch (each in a pass
    /// of its own); waits for them and adds each dispatch's time to the profile.
    fn run_profiled(&mut self, program: usize) -> Result<()> {
        let label = self.programs[program].label.clone();
        let what = format!("profiling program `{label}`");
        let n = self.programs[program].dispatches.len();
        if n == 0 {
            return Ok(());
        }
        let profile = self.profile.get_or_insert_with(Vec::new);
        if profile.len() <= program {
            profile.resize_with(program + 1, || None);
        }
        if profile[program].is_none() {
            profile[program] = Some(Self::program_times(&self.device, &label, n));
        }
        self.scoped(&what, |s| {
            let p = &s.programs[program];
            let t = s.profile.as_ref().and_then(|v| v[program].as_ref()).expect("created above");
            let mut encoder =
                s.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(&p.label) });
            for (i, d) in p.dispatches.iter().enumerate() {
                let (set, query) = (i * 2 / QUERIES_PER_SET as usize, (i * 2) as u32 % QUERIES_PER_SET);
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&p.label),
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &t.sets[set],
                        beginning_of_pass_write_index: Some(query),
                        end_of_pass_write_index: Some(query + 1),
                    }),
                });
                pass.set_pipeline(&d.pipeline);
                pass.set_bind_group(0, &d.bind_group, &[]);
                pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
            }
            let set_bytes = u64::from(QUERIES_PER_SET) * wgpu::QUERY_SIZE as u64;
            let mut left = 2 * n as u32;
            for (k, set) in t.sets.iter().enumerate() {
                let count = left.min(QUERIES_PER_SET);
                encoder.resolve_query_set(set, 0..count, &t.resolved, k as u64 * set_bytes);
                left -= count;
            }
            encoder.copy_buffer_to_buffer(&t.resolved, 0, &t.readback, 0, t.resolved.size());
            s.queue.submit([encoder.finish()]);
            Ok(())
        })?;
        let readback = self.profile.as_ref().and_then(|v| v[program].as_ref()).expect("created above").readback.clone();
        let period = f64::from(self.queue.get_timestamp_period());
        let times: Vec<f64> = self.mapped(&readback, &what, |bytes| {
            let ticks: &[u64] = bytemuck::cast_slice(bytes);
            ticks.chunks_exact(2).take(n).map(|pair| pair[1].saturating_sub(pair[0]) as f64 * period).collect()
        })?;
        let t = self.profile.as_mut().and_then(|v| v[program].as_mut()).expect("created above");
        t.nanoseconds.iter_mut().zip(times).for_each(|(ns, dt)| *ns += dt);
        t.runs += 1;
        self.check_uncaptured(&what)
    }

    /// Query sets for `dispatches` dispatches (two timestamps each) and the buffers they resolve
    /// through.
    fn program_times(device: &wgpu::Device, label: &str, dispatches: usize) -> ProgramTimes {
        let queries = 2 * dispatches as u32;
        let sets = (0..queries.div_ceil(QUERIES_PER_SET))
            .map(|k| {
                device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some(&format!("{label}.timestamps.{k}")),
                    ty: wgpu::QueryType::Timestamp,
                    count: (queries - k * QUERIES_PER_SET).min(QUERIES_PER_SET),
                })
            })
            .collect::<Vec<_>>();
        let size = sets.len() as u64 * u64::from(QUERIES_PER_SET) * wgpu::QUERY_SIZE as u64;
        let buffer = |what: &str, usage| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(&format!("{label}.timestamps.{what}")),
                size,
                usage,
                mapped_at_creation: false,
            })
        };
        ProgramTimes {
            resolved: buffer("resolved", wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC),
            readback: buffer("readback", wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST),
            sets,
            runs: 0,
            nanoseconds: vec![0.0; dispatches],
        }
    }

    /// Writes 32-bit words at a word offset of instance `instance`'s copy of tensor `id`.
    pub(crate) fn write_to(&mut self, instance: usize, id: BufferId, offset: usize, words: &[u32]) -> Result<()> {
        if words.is_empty() {
            return Ok(());
        }
        let at = instance as u64 * self.slices[id as usize].stride + offset as u64 * 4;
        self.queue.write_buffer(&self.buffers[id as usize], at, bytemuck::cast_slice(words));
        Ok(())
    }

    /// Reads instance `instance`'s copy of tensor `id` (waits for queued work).
    pub(crate) fn read_from(&mut self, instance: usize, id: BufferId) -> Result<Vec<u32>> {
        let Slice { len, size, stride } = self.slices[id as usize];
        let label = self.labels[id as usize].clone();
        let what = format!("reading `{label}`");
        let device = self.device.clone();
        let staging = self
            .staging
            .entry(size)
            .or_insert_with(|| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(&format!("staging.{size}B")),
                    size,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            })
            .clone();
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(&format!("{label}.read")) });
        encoder.copy_buffer_to_buffer(&self.buffers[id as usize], instance as u64 * stride, &staging, 0, size);
        self.queue.submit([encoder.finish()]);
        let words = self.mapped(&staging, &what, |bytes| bytemuck::cast_slice::<u8, u32>(bytes)[..len].to_vec())?;
        self.check_uncaptured(&what)?;
        Ok(words)
    }

    /// Compiles a program over instance `instance`'s copies of its tensors; returns its index.
    pub(crate) fn compile_for(&mut self, instance: usize, label: &str, kernels: &[Kernel]) -> Result<usize> {
        let tuning = self.tuning;
        let dispatches = self.scoped(&format!("compiling program `{label}`"), |s| {
            Ok(kernels
                .iter()
                .enumerate()
                .map(|(i, k)| s.dispatch(label, i, &shaders::lower(k, &tuning), instance, 1))
                .collect::<Vec<_>>())
        })?;
        let summaries = kernels.iter().map(Kernel::summary).collect();
        self.programs.push(CompiledProgram { label: label.to_string(), dispatches, summaries });
        Ok(self.programs.len() - 1)
    }

    /// Compiles one program for copies `first ..` of `members.len()` seeds, `members[i]` being the
    /// kernels of copy `first + i`, each list the same length: a kernel that is the same for every
    /// copy (the same ids and constants), whose entry is instanced and whose tensors' copies fit one
    /// binding is one dispatch over all of them; any other is one dispatch per copy, in copy order. Each copy's kernels keep their order.
    pub(crate) fn compile_copies(&mut self, label: &str, members: &[&[Kernel]], first: usize) -> Result<usize> {
        let tuning = self.tuning;
        let (mut dispatches, mut summaries) = (Vec::new(), Vec::new());
        self.scoped(&format!("compiling program `{label}` for {} seeds", members.len()), |s| {
            for (j, kernel) in members[0].iter().enumerate() {
                let launch = shaders::lower(kernel, &tuning);
                if launch.entry.instanced() && members.iter().all(|m| m[j] == *kernel) && s.fits(&launch, members.len())
                {
                    dispatches.push(s.dispatch(label, j, &launch, first, members.len()));
                    summaries.push(kernel.summary());
                    continue;
                }
                for (i, m) in members.iter().enumerate() {
                    dispatches.push(s.dispatch(label, j, &shaders::lower(&m[j], &tuning), first + i, 1));
                    summaries.push(m[j].summary());
                }
            }
            Ok(())
        })?;
        self.programs.push(CompiledProgram { label: label.to_string(), dispatches, summaries });
        Ok(self.programs.len() - 1)
    }

    /// The label program `program` was compiled with.
    pub(crate) fn program_label(&self, program: usize) -> &str {
        &self.programs[program].label
    }

    /// Whether one binding can cover `count` copies of every tensor of `launch` (a large replay
    /// buffer of many seeds may not: its kernels then run one dispatch per copy).
    fn fits(&self, launch: &Launch, count: usize) -> bool {
        let max = self.limits.max_storage_buffer_binding_size;
        launch.slots.iter().all(|slot| match *slot {
            Slot::Tensor(id) => {
                let slice = self.slices[id as usize];
                slice.span(count) <= max
            }
            Slot::DummyRead | Slot::DummyWrite => true,
        })
    }

    /// Queues one run of each of `programs`, in order, as one pass in one submission.
    pub(crate) fn submit(&mut self, programs: &[usize]) -> Result<()> {
        let labels: Vec<&str> = programs.iter().map(|&p| self.programs[p].label.as_str()).collect();
        let label = labels.join(" + ");
        self.scoped(&format!("running program `{label}`"), |s| {
            let mut encoder = s.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(&label) });
            {
                let mut pass = encoder
                    .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(&label), timestamp_writes: None });
                for d in programs.iter().flat_map(|&p| &s.programs[p].dispatches) {
                    pass.set_pipeline(&d.pipeline);
                    pass.set_bind_group(0, &d.bind_group, &[]);
                    pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                }
            }
            s.queue.submit([encoder.finish()]);
            Ok(())
        })
    }

    /// The workgroup shapes this backend uses (chosen per adapter kind).
    #[allow(dead_code)]
    pub(crate) fn tuning(&self) -> Tuning {
        self.tuning
    }
}

impl Backend for WgpuBackend {
    fn info(&self) -> BackendInfo {
        self.info.clone()
    }

    fn create(&mut self, id: BufferId, info: &TensorInfo) -> Result<()> {
        debug_assert_eq!(id as usize, self.buffers.len(), "ids are assigned densely");
        let size = (info.len() as u64 * 4).div_ceil(BUFFER_ALIGN) * BUFFER_ALIGN;
        let align = u64::from(self.limits.min_storage_buffer_offset_alignment).max(BUFFER_ALIGN);
        let stride = if self.instances == 1 { size } else { size.div_ceil(align) * align };
        let slice = Slice { len: info.len(), size, stride };
        let bytes = slice.span(self.instances);
        let (binding, buffer) = (self.limits.max_storage_buffer_binding_size, self.limits.max_buffer_size);
        if size > binding.min(buffer) || bytes > buffer {
            let copies = if self.instances == 1 { String::new() } else { format!(" ({} copies)", self.instances) };
            return Err(Error::Tensor {
                label: info.label.clone(),
                detail: format!(
                    "shape {:?}{copies} needs {bytes} bytes, more than the adapter's largest storage binding \
                     ({binding} bytes) or buffer ({buffer} bytes) on `{}`",
                    info.shape, self.info.adapter
                ),
            });
        }
        let label = info.label.clone();
        let buffer = self.scoped(&format!("creating buffer `{label}`"), |s| {
            Ok(s.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(&label),
                size: bytes,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }))
        })?;
        self.buffers.push(buffer);
        self.slices.push(slice);
        self.labels.push(info.label.clone());
        Ok(())
    }

    fn write(&mut self, id: BufferId, offset: usize, words: &[u32]) -> Result<()> {
        self.write_to(0, id, offset, words)
    }

    fn read(&mut self, id: BufferId) -> Result<Vec<u32>> {
        self.read_from(0, id)
    }

    fn compile(&mut self, label: &str, kernels: &[Kernel], _tensors: &[TensorInfo]) -> Result<usize> {
        self.compile_for(0, label, kernels)
    }

    fn run(&mut self, program: usize) -> Result<()> {
        if self.profile.is_some() {
            return self.run_profiled(program);
        }
        self.submit(&[program])
    }

    fn sync(&mut self) -> Result<()> {
        self.wait("sync")?;
        self.check_uncaptured("sync")
    }

    fn start_profile(&mut self) -> Result<()> {
        if !self.timestamps {
            return Err(Error::Input(format!(
                "kernel profiling on wgpu needs timestamp queries, which adapter `{}` does not offer: run with \
                 --device cpu",
                self.info.adapter
            )));
        }
        self.profile = Some(Vec::new());
        Ok(())
    }

    fn profile(&self) -> Vec<super::device::KernelTime> {
        let Some(profile) = &self.profile else { return Vec::new() };
        let mut rows = Vec::new();
        for (p, times) in self.programs.iter().zip(profile) {
            let Some(t) = times else { continue };
            for (summary, ns) in p.summaries.iter().zip(&t.nanoseconds) {
                rows.push(super::device::KernelTime {
                    program: p.label.clone(),
                    kernel: summary.clone(),
                    runs: t.runs,
                    seconds: ns * 1e-9,
                });
            }
        }
        rows
    }
}
