use super::context::GpuContext;
use super::shader::compose_shader;
use crate::error::{NdvgError, Result};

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
        Self { file, entry, consts: Vec::new(), flags: Vec::new() }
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
            let c: Vec<String> = self.consts.iter().map(|(k, v)| format!("{k}={v}")).collect();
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
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    /// Group-0 binding number of every resource variable the composed shader declares.
    bindings: Vec<(String, u32)>,
}

/// The group-0 resource variables of a composed shader with their binding numbers.
pub fn reflect_bindings(file: &str, source: &str) -> Result<Vec<(String, u32)>> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| NdvgError::Shader { file: format!("{file}.wgsl"), message: e.emit_to_string(source) })?;
    Ok(module.global_variables.iter().filter_map(|(_, v)| Some((v.name.clone()?, v.binding.as_ref().filter(|b| b.group == 0)?.binding))).collect())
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
        let started = std::time::Instant::now();
        let (pipeline, layout) = ctx.scoped(&name, &|| "pipeline creation".into(), || {
            let desc = wgpu::ShaderModuleDescriptor { label: Some(&name), source: wgpu::ShaderSource::Wgsl(source.as_str().into()) };
            let module = if ctx.checked_shaders() {
                ctx.device.create_shader_module(desc)
            } else {
                // SAFETY: every kernel guards its own indices against its sizes (the tests
                // compare each against its reference with checks on and off), every loop has
                // a bounded trip count, and no divisor can be zero; on Vulkan the driver's
                // robust buffer access (which wgpu always enables) still confines accesses to
                // their bindings.
                unsafe { ctx.device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked()) }
            };
            let pipeline = ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&name),
                layout: None,
                module: &module,
                entry_point: Some(spec.entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &[],
                    // Our kernels initialise the workgroup memory they read.
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
            let layout = pipeline.get_bind_group_layout(0);
            (pipeline, layout)
        })?;
        log::debug!("compiled {name} in {:.2}s", started.elapsed().as_secs_f64());
        let bindings = reflect_bindings(spec.file, &source)?;
        Ok(Self { name, pipeline, layout, bindings })
    }

    /// The binding number of the shader variable `var`.
    pub fn binding(&self, var: &str) -> Result<u32> {
        self.bindings.iter().find(|(n, _)| n == var).map(|(_, b)| *b).ok_or_else(|| {
            let known: Vec<&str> = self.bindings.iter().map(|(n, _)| n.as_str()).collect();
            NdvgError::Gpu { kernel: self.name.clone(), sizes: String::new(), message: format!("the shader declares no binding '{var}' (it has {known:?})") }
        })
    }

    /// Records one dispatch in its own compute pass (so the profiler can time it), with each
    /// buffer bound to the shader variable it is named after.
    pub fn dispatch(&self, ctx: &GpuContext, encoder: &mut wgpu::CommandEncoder, bindings: &[(&str, wgpu::BindingResource<'_>)], groups: [u32; 3]) -> Result<()> {
        let max = ctx.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(NdvgError::Gpu { kernel: self.name.clone(), sizes: format!("workgroups {groups:?}"), message: format!("more than {max} workgroups in one dimension") });
        }
        super::context::Counters::add(&ctx.counters.bind_groups);
        super::context::Counters::add(&ctx.counters.dispatches);
        let entries = bindings.iter().map(|(var, r)| Ok(wgpu::BindGroupEntry { binding: self.binding(var)?, resource: r.clone() })).collect::<Result<Vec<_>>>()?;
        let bind_group = ctx.scoped(&self.name, &|| format!("bind group with {} bindings", entries.len()), || {
            ctx.device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some(&self.name), layout: &self.layout, entries: &entries })
        })?;
        ctx.with_timestamps(&self.name, |timestamp_writes| {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(&self.name), timestamp_writes });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        });
        Ok(())
    }
}
