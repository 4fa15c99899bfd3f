use super::bindings::{Bind, BindKey};
use super::context::GpuContext;
use super::shader::compose_shader;
use super::tensor::GpuTensor;
use crate::error::{NdvgError, Result};
use std::sync::atomic::{AtomicU64, Ordering};

/// Kernel ids, unique in the process: part of the bind-group cache's key.
static NEXT_KERNEL: AtomicU64 = AtomicU64::new(1);

/// What to compile: a shader file of `shaders/`, an entry point, compile-time constants
/// (emitted as WGSL `const` declarations) and `#ifdef` flags.
#[derive(Clone, Debug)]
pub struct KernelSpec {
    pub file: &'static str,
    pub entry: &'static str,
    pub consts: Vec<(&'static str, u32)>,
    pub flags: Vec<&'static str>,
}

impl KernelSpec {
    pub fn new(file: &'static str, entry: &'static str) -> Self {
        Self {
            file,
            entry,
            consts: Vec::new(),
            flags: Vec::new(),
        }
    }

    pub fn with_const(mut self, name: &'static str, value: u32) -> Self {
        self.consts.push((name, value));
        self
    }

    pub fn with_flag(mut self, flag: &'static str) -> Self {
        self.flags.push(flag);
        self
    }

    pub(crate) fn cache_key(&self) -> String {
        let mut flags = self.flags.clone();
        flags.sort_unstable();
        format!("{}:{}:{:?}:{:?}", self.file, self.entry, self.consts, flags)
    }

    /// A short name for errors and profiles, e.g. `mlp.forward[IN=88,...]`.
    pub fn display_name(&self) -> String {
        if self.consts.is_empty() {
            format!("{}.{}", self.file, self.entry)
        } else {
            let c: Vec<String> = self
                .consts
                .iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect();
            format!("{}.{}[{}]", self.file, self.entry, c.join(","))
        }
    }
}

/// A compiled compute pipeline. Binding convention: [`ComputeKernel::dispatch`] names each
/// buffer by the variable its shader declares; the numbers come from the shader itself
/// (reflected when the pipeline is built), so the Rust side never repeats them. The bind
/// group layout is derived from the shader, so every declared binding of an entry point must
/// be used by it.
pub struct ComputeKernel {
    pub name: String,
    id: u64,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    /// Group-0 binding number of every resource variable the composed shader declares.
    bindings: Vec<(String, u32)>,
    /// The bindings the entry point uses, as its layout declares them.
    used: Vec<UsedBinding>,
}

/// A group-0 binding an entry point uses.
#[derive(Clone, Debug)]
struct UsedBinding {
    name: String,
    binding: u32,
    kind: BindingKind,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BindingKind {
    Storage {
        read_only: bool,
    },
    /// A uniform struct: a parameter block of the uniform ring, bound at a dynamic offset.
    UniformBlock,
    /// A uniform array: a range of a tensor (the MLP kernels' weights).
    UniformArray,
}

/// The group-0 bindings entry point `entry` of a composed shader uses (what wgpu's automatic
/// layout would hold), with their kinds: the explicit layout that lets parameter blocks be
/// bound at dynamic offsets.
fn reflect_entry(file: &str, source: &str, entry: &str) -> Result<Vec<UsedBinding>> {
    let err = |message: String| NdvgError::Shader {
        file: format!("{file}.wgsl"),
        message,
    };
    let module = naga::front::wgsl::parse_str(source).map_err(|e| err(e.emit_to_string(source)))?;
    // Only the analysis (which globals each function uses) is needed; wgpu validates fully.
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::empty(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| err(format!("{e:?}")))?;
    let index = module
        .entry_points
        .iter()
        .position(|e| e.name == entry)
        .ok_or_else(|| err(format!("no entry point '{entry}'")))?;
    let uses = info.get_entry_point(index);
    let mut used = Vec::new();
    for (handle, var) in module.global_variables.iter() {
        let Some(binding) = var.binding.as_ref().filter(|b| b.group == 0) else {
            continue;
        };
        if uses[handle].is_empty() {
            continue;
        }
        let name = var.name.clone().unwrap_or_default();
        let kind = match var.space {
            naga::AddressSpace::Storage { access } => BindingKind::Storage {
                read_only: !access.contains(naga::StorageAccess::STORE),
            },
            naga::AddressSpace::Uniform
                if matches!(module.types[var.ty].inner, naga::TypeInner::Struct { .. }) =>
            {
                BindingKind::UniformBlock
            }
            naga::AddressSpace::Uniform => BindingKind::UniformArray,
            other => {
                return Err(err(format!(
                    "binding '{name}' is in address space {other:?}, which the kernels do not bind"
                )))
            }
        };
        used.push(UsedBinding {
            name,
            binding: binding.binding,
            kind,
        });
    }
    used.sort_by_key(|u| u.binding);
    Ok(used)
}

/// The group-0 resource variables of a composed shader with their binding numbers.
pub fn reflect_bindings(file: &str, source: &str) -> Result<Vec<(String, u32)>> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| NdvgError::Shader {
        file: format!("{file}.wgsl"),
        message: e.emit_to_string(source),
    })?;
    Ok(module
        .global_variables
        .iter()
        .filter_map(|(_, v)| {
            Some((
                v.name.clone()?,
                v.binding.as_ref().filter(|b| b.group == 0)?.binding,
            ))
        })
        .collect())
}

/// Workgroup counts for `n_items` one-per-invocation items in workgroups of `wg_size`,
/// tiled into 2-D because a dimension holds at most 65,535 workgroups. Shaders recover the
/// linear index as `gid.x + gid.y * nwg.x * WG`.
pub fn groups_1d(n_items: u64, wg_size: u32) -> [u32; 3] {
    let groups = n_items.div_ceil(wg_size as u64).max(1);
    let x = groups.min(65_535);
    let y = groups.div_ceil(x);
    [x as u32, y as u32, 1]
}

impl ComputeKernel {
    pub(crate) fn compile(ctx: &GpuContext, spec: &KernelSpec) -> Result<Self> {
        let name = spec.display_name();
        let source = compose_shader(spec.file, &spec.consts, &spec.flags)?;
        let used = reflect_entry(spec.file, &source, spec.entry)?;
        let started = std::time::Instant::now();
        let (pipeline, layout) = ctx.scoped(&name, &|| "pipeline creation".into(), || {
            let entries: Vec<wgpu::BindGroupLayoutEntry> = used
                .iter()
                .map(|u| wgpu::BindGroupLayoutEntry {
                    binding: u.binding,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: match u.kind {
                            BindingKind::Storage { read_only } => {
                                wgpu::BufferBindingType::Storage { read_only }
                            }
                            BindingKind::UniformBlock | BindingKind::UniformArray => {
                                wgpu::BufferBindingType::Uniform
                            }
                        },
                        has_dynamic_offset: u.kind == BindingKind::UniformBlock,
                        min_binding_size: None,
                    },
                    count: None,
                })
                .collect();
            let layout = ctx
                .device
                .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                    label: Some(&name),
                    entries: &entries,
                });
            let pipeline_layout =
                ctx.device
                    .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                        label: Some(&name),
                        bind_group_layouts: &[Some(&layout)],
                        immediate_size: 0,
                    });
            let desc = wgpu::ShaderModuleDescriptor {
                label: Some(&name),
                source: wgpu::ShaderSource::Wgsl(source.as_str().into()),
            };
            let module = if ctx.checked_shaders() {
                ctx.device.create_shader_module(desc)
            } else {
                // SAFETY: every kernel guards its own indices against its sizes (the tests
                // compare each against its reference with checks on and off), every loop has
                // a bounded trip count, and no divisor can be zero; on Vulkan the driver's
                // robust buffer access (which wgpu always enables) still confines accesses to
                // their bindings.
                unsafe {
                    ctx.device
                        .create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
                }
            };
            let pipeline = ctx
                .device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&name),
                    layout: Some(&pipeline_layout),
                    module: &module,
                    entry_point: Some(spec.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &[],
                        // Our kernels initialise the workgroup memory they read.
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                });
            (pipeline, layout)
        })?;
        log::debug!("compiled {name} in {:.2}s", started.elapsed().as_secs_f64());
        let bindings = reflect_bindings(spec.file, &source)?;
        Ok(Self {
            name,
            id: NEXT_KERNEL.fetch_add(1, Ordering::Relaxed),
            pipeline,
            layout,
            bindings,
            used,
        })
    }

    /// The binding number of the shader variable `var`.
    pub fn binding(&self, var: &str) -> Result<u32> {
        self.bindings
            .iter()
            .find(|(n, _)| n == var)
            .map(|(_, b)| *b)
            .ok_or_else(|| {
                let known: Vec<&str> = self.bindings.iter().map(|(n, _)| n.as_str()).collect();
                NdvgError::Gpu {
                    kernel: self.name.clone(),
                    sizes: String::new(),
                    message: format!("the shader declares no binding '{var}' (it has {known:?})"),
                }
            })
    }

    /// Records one dispatch in its own compute pass (so the profiler can time it), with each
    /// resource bound to the shader variable it is named after. The bind group is the cached
    /// one where these resources were bound before; parameter blocks go at dynamic offsets.
    pub fn dispatch(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        bindings: &[(&str, Bind<'_>)],
        groups: [u32; 3],
    ) -> Result<()> {
        let max = ctx.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(NdvgError::Gpu {
                kernel: self.name.clone(),
                sizes: format!("workgroups {groups:?}"),
                message: format!("more than {max} workgroups in one dimension"),
            });
        }
        self.launch(ctx, encoder, bindings, Launch::Direct(groups))
    }

    /// [`Self::dispatch`] with the workgroup counts read by the device from `args` (three
    /// u32 at byte `offset`, written by earlier work): see [`super::rows`].
    pub fn dispatch_indirect(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        bindings: &[(&str, Bind<'_>)],
        args: &GpuTensor,
        offset: u64,
    ) -> Result<()> {
        if offset + 12 > args.len as u64 * 4 || !offset.is_multiple_of(4) {
            return Err(NdvgError::Gpu {
                kernel: self.name.clone(),
                sizes: format!(
                    "indirect args at byte {offset} of '{}' ({} values)",
                    args.label, args.len
                ),
                message: "out of range".into(),
            });
        }
        self.launch(ctx, encoder, bindings, Launch::Indirect(args, offset))
    }

    fn launch(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        bindings: &[(&str, Bind<'_>)],
        launch: Launch<'_>,
    ) -> Result<()> {
        super::counters::Counters::add(&ctx.counters.dispatches);
        let mut numbered = Vec::with_capacity(bindings.len());
        for (var, b) in bindings {
            let n = self.binding(var)?;
            let used = self.used.iter().find(|u| u.binding == n);
            let block = matches!(b, Bind::Uniform(_));
            if used.is_some_and(|u| (u.kind == BindingKind::UniformBlock) != block) {
                let want = if block {
                    "a tensor"
                } else {
                    "a parameter block (GpuContext::uniform_block)"
                };
                return Err(NdvgError::Gpu {
                    kernel: self.name.clone(),
                    sizes: String::new(),
                    message: format!("binding '{var}' takes {want}"),
                });
            }
            numbered.push((n, b));
        }
        if let Some(missing) = self
            .used
            .iter()
            .find(|u| !numbered.iter().any(|(n, _)| *n == u.binding))
        {
            return Err(NdvgError::Gpu {
                kernel: self.name.clone(),
                sizes: String::new(),
                message: format!(
                    "the dispatch binds nothing to '{}', which the entry point uses",
                    missing.name
                ),
            });
        }
        // Dynamic offsets are given in binding order.
        numbered.sort_by_key(|(n, _)| *n);
        let key = BindKey::new(self.id, &numbered);
        let bind_group = match ctx.bind_groups.get(&key) {
            Some(g) => g,
            None => {
                super::counters::Counters::add(&ctx.counters.bind_groups);
                let entries: Vec<wgpu::BindGroupEntry> = numbered
                    .iter()
                    .map(|(n, b)| wgpu::BindGroupEntry {
                        binding: *n,
                        resource: resource(b),
                    })
                    .collect();
                let g = ctx.scoped(
                    &self.name,
                    &|| format!("bind group with {} bindings", entries.len()),
                    || {
                        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                            label: Some(&self.name),
                            layout: &self.layout,
                            entries: &entries,
                        })
                    },
                )?;
                ctx.bind_groups.insert(key, g.clone());
                g
            }
        };
        let offsets: Vec<u32> = numbered
            .iter()
            .filter_map(|(_, b)| match b {
                Bind::Uniform(u) => Some(u.offset),
                _ => None,
            })
            .collect();
        ctx.with_timestamps(&self.name, |timestamp_writes| {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(&self.name),
                timestamp_writes,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind_group, &offsets);
            match launch {
                Launch::Direct(groups) => pass.dispatch_workgroups(groups[0], groups[1], groups[2]),
                Launch::Indirect(args, offset) => {
                    pass.dispatch_workgroups_indirect(&args.buffer, offset)
                }
            }
        });
        Ok(())
    }
}

/// Where a dispatch's workgroup counts come from.
enum Launch<'a> {
    Direct([u32; 3]),
    Indirect(&'a GpuTensor, u64),
}

/// The wgpu resource of a binding.
fn resource<'a>(b: &Bind<'a>) -> wgpu::BindingResource<'a> {
    match b {
        Bind::Tensor(t) => t.buffer.as_entire_binding(),
        Bind::Range {
            tensor,
            offset,
            size,
        } => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer: &tensor.buffer,
            offset: *offset,
            size: std::num::NonZeroU64::new(*size),
        }),
        Bind::Uniform(u) => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer: &u.buffer,
            offset: 0,
            size: std::num::NonZeroU64::new(u.size),
        }),
    }
}
