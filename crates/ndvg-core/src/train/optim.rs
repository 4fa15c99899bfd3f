//! Adam over named parameter groups, each with its own base learning rate, sharing one
//! step counter and one exponential decay (lr = base * 0.1^(step / decay_steps)).
//!
//! Every step is guarded on the GPU: each gradient is checked for NaN and infinities first,
//! and where any is found no group is updated (parameters and moments keep their values).
//! The device counts such steps per group; [`Optimizer::take_skipped`] reads and resets the
//! counts (at a step that synchronises anyway), so the guard costs no host wait. One more
//! guard slot takes a flag from the step itself: a step whose surviving samples overflowed
//! the buffers that hold them (their count stayed on the device) is not applied either.

use crate::gpu::{GpuContext, GpuTensor};
use crate::kernels::{Adam, AdamGroup, AdamHyper, StepGuard};
use crate::{NdvgError, Result};

#[derive(Clone, Debug)]
pub struct GroupSpec {
    pub name: &'static str,
    pub lr: f64,
    /// The reference's masked update for voxel grids: elements with zero gradient keep
    /// their value and moments.
    pub skip_zero_grad: bool,
    /// A frozen group is neither checked nor updated (an ablation that leaves a part out).
    pub frozen: bool,
}

struct Group {
    spec: GroupSpec,
    /// (first moment, second moment) for each tensor of the group.
    moments: Vec<(GpuTensor, GpuTensor)>,
    /// Per tensor, factors of its elements' rates ([`Optimizer::set_element_lr`]).
    lr_scales: Vec<Option<GpuTensor>>,
}

/// Steps the guard did not apply since the last [`Optimizer::take_skipped`].
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct SkippedSteps {
    pub steps: u32,
    /// (group, steps in which its gradient was not finite), for the groups with any.
    pub groups: Vec<(&'static str, u32)>,
    /// Steps whose surviving samples overflowed the buffers that hold them (not a fault of
    /// the model: the buffers grow).
    pub overflowed: u32,
}

/// The guard slot after the groups' that a step's own flag sets (as an offset from the
/// groups' count).
const SAMPLE_OVERFLOW: usize = 0;

pub struct Optimizer {
    adam: Adam,
    groups: Vec<Group>,
    /// One slot per group, set where its gradient is not finite this step, then the
    /// step's own flag ([`SAMPLE_OVERFLOW`]).
    guard: GpuTensor,
    /// Per guard slot, then in all, the steps not applied.
    totals: GpuTensor,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken since the optimiser was (re)built.
    pub step: u32,
}

impl Optimizer {
    /// `sizes[g]` lists the element count of each tensor of group g.
    pub fn new(ctx: &GpuContext, specs: Vec<GroupSpec>, sizes: &[Vec<usize>]) -> Result<Self> {
        if specs.len() != sizes.len() {
            return Err(NdvgError::invalid("Optimizer", "one size list per group"));
        }
        let mut groups = Vec::new();
        for (spec, sz) in specs.into_iter().zip(sizes) {
            let moments = sz
                .iter()
                .map(|&n| {
                    Ok((
                        GpuTensor::zeros(ctx, &format!("{} m", spec.name), n)?,
                        GpuTensor::zeros(ctx, &format!("{} v", spec.name), n)?,
                    ))
                })
                .collect::<Result<Vec<_>>>()?;
            let lr_scales = moments.iter().map(|_| None).collect();
            groups.push(Group {
                spec,
                moments,
                lr_scales,
            });
        }
        let guard = GpuTensor::zeros(ctx, "optimiser guard", groups.len() + 1)?;
        let totals = GpuTensor::zeros(ctx, "optimiser skipped steps", groups.len() + 2)?;
        Ok(Self {
            adam: Adam::new(ctx)?,
            groups,
            guard,
            totals,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            step: 0,
        })
    }

    /// Records one step. `params[g]` lists (parameter, gradient) for each tensor of group g;
    /// `lr_scale` multiplies every group's base rate (the decay). With `skip_if` (a tensor
    /// and a word of it, written earlier in the submission), the step is not applied where
    /// that word is not 0.
    pub fn step(
        &mut self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &[Vec<(&GpuTensor, &GpuTensor)>],
        lr_scale: f64,
        skip_if: Option<(&GpuTensor, usize)>,
    ) -> Result<()> {
        if params.len() != self.groups.len() {
            return Err(NdvgError::invalid(
                "Optimizer::step",
                format!("{} groups given, {} built", params.len(), self.groups.len()),
            ));
        }
        self.step += 1;
        for (slot, (g, ps)) in self.groups.iter().zip(params).enumerate() {
            if ps.len() != g.moments.len() {
                return Err(NdvgError::invalid(
                    "Optimizer::step",
                    format!(
                        "group '{}': {} tensors given, {} built",
                        g.spec.name,
                        ps.len(),
                        g.moments.len()
                    ),
                ));
            }
            if g.spec.frozen {
                continue;
            }
            for (_, grad) in ps {
                self.adam
                    .check_finite(ctx, enc, grad, &self.guard, slot as u32)?;
            }
        }
        let n_groups = self.groups.len();
        if let Some((flag, word)) = skip_if {
            if word >= flag.len {
                return Err(NdvgError::invalid(
                    "Optimizer::step",
                    format!("word {word} of '{}' ({} words)", flag.label, flag.len),
                ));
            }
            enc.copy_buffer_to_buffer(
                &flag.buffer,
                4 * word as u64,
                &self.guard.buffer,
                4 * (n_groups + SAMPLE_OVERFLOW) as u64,
                Some(4),
            );
        }
        let slots = (n_groups + 1) as u32;
        for (g, ps) in self
            .groups
            .iter()
            .zip(params)
            .filter(|(g, _)| !g.spec.frozen)
        {
            let h = AdamHyper {
                lr: g.spec.lr * lr_scale,
                beta1: self.beta1,
                beta2: self.beta2,
                eps: self.eps,
                skip_zero_grad: g.spec.skip_zero_grad,
            };
            for (((p, grad), (m, v)), scale) in ps.iter().zip(&g.moments).zip(&g.lr_scales) {
                let group = AdamGroup {
                    lr_scale: scale.as_ref(),
                    ..AdamGroup::new(p, grad, m, v)
                };
                let guard = StepGuard {
                    flags: &self.guard,
                    slots,
                };
                self.adam
                    .guarded_step(ctx, enc, &h, self.step, group, guard)?;
            }
        }
        self.adam.tally(ctx, enc, &self.guard, &self.totals, slots)
    }

    /// Multiplies the rate of each element of tensor `tensor` of group `group` by its value
    /// in `scale` from the next step on (the view-count learning rate), until the optimiser
    /// is rebuilt.
    pub fn set_element_lr(
        &mut self,
        ctx: &GpuContext,
        group: &str,
        tensor: usize,
        scale: &[f32],
    ) -> Result<()> {
        let bad = |m: String| NdvgError::invalid("Optimizer::set_element_lr", m);
        let g = self
            .groups
            .iter_mut()
            .find(|g| g.spec.name == group)
            .ok_or_else(|| bad(format!("no group '{group}'")))?;
        let (m, _) = g
            .moments
            .get(tensor)
            .ok_or_else(|| bad(format!("group '{group}' has no tensor {tensor}")))?;
        if m.len != scale.len() {
            return Err(bad(format!(
                "{} factors for the {} elements of group '{group}' tensor {tensor}",
                scale.len(),
                m.len
            )));
        }
        g.lr_scales[tensor] = Some(GpuTensor::from_slice(
            ctx,
            &format!("{group} learning-rate factors"),
            scale,
        )?);
        Ok(())
    }

    /// The steps the guard did not apply since the last call, and the groups whose
    /// gradients caused it; resets the counts. Reads from the device (a blocking wait).
    pub fn take_skipped(&self, ctx: &GpuContext) -> Result<SkippedSteps> {
        self.skipped_from(ctx, &self.totals.read_u32(ctx)?)
    }

    /// Words of the guard's counts ([`Self::record_counts_copy`]).
    pub fn count_words(&self) -> usize {
        self.groups.len() + 2
    }

    /// Records a copy of the guard's counts into `dst` from word `offset` on, to be read
    /// with other values in one wait and passed to [`Self::skipped_from`].
    pub fn record_counts_copy(
        &self,
        enc: &mut wgpu::CommandEncoder,
        dst: &GpuTensor,
        offset: usize,
    ) {
        enc.copy_buffer_to_buffer(
            &self.totals.buffer,
            0,
            &dst.buffer,
            4 * offset as u64,
            Some(4 * self.count_words() as u64),
        );
    }

    /// [`Self::take_skipped`] from counts already read back (the first
    /// [`Self::count_words`] of `t`); resets the counts on the device.
    pub fn skipped_from(&self, ctx: &GpuContext, t: &[u32]) -> Result<SkippedSteps> {
        let n = self.groups.len();
        let t = &t[..(n + 2).min(t.len())];
        if t.len() < n + 2 {
            return Err(crate::NdvgError::invalid(
                "Optimizer::skipped_from",
                format!("{} counts for {} groups", t.len(), n),
            ));
        }
        if t.iter().all(|&c| c == 0) {
            return Ok(SkippedSteps::default());
        }
        self.totals.write(ctx, &vec![0u32; n + 2])?;
        let groups = self
            .groups
            .iter()
            .zip(t.iter())
            .filter(|(_, &c)| c > 0)
            .map(|(g, &c)| (g.spec.name, c))
            .collect();
        Ok(SkippedSteps {
            steps: t[n + 1],
            groups,
            overflowed: t[n + SAMPLE_OVERFLOW],
        })
    }

    /// The moments as host tensors named `adam.{group}.{tensor}.{m|v}`, for checkpoints.
    pub fn state(&self, ctx: &GpuContext) -> Result<Vec<(String, Vec<f32>)>> {
        let mut out = Vec::new();
        for (g, group) in self.groups.iter().enumerate() {
            for (k, (m, v)) in group.moments.iter().enumerate() {
                out.push((format!("adam.{g}.{k}.m"), m.read_f32(ctx)?));
                out.push((format!("adam.{g}.{k}.v"), v.read_f32(ctx)?));
            }
        }
        Ok(out)
    }

    /// Restores moments saved by [`Optimizer::state`]; `get` returns the tensor of a name.
    pub fn restore(
        &mut self,
        ctx: &GpuContext,
        step: u32,
        mut get: impl FnMut(&str, usize) -> Result<Vec<f32>>,
    ) -> Result<()> {
        for (g, group) in self.groups.iter().enumerate() {
            for (k, (m, v)) in group.moments.iter().enumerate() {
                m.write(ctx, &get(&format!("adam.{g}.{k}.m"), m.len)?)?;
                v.write(ctx, &get(&format!("adam.{g}.{k}.v"), v.len)?)?;
            }
        }
        self.step = step;
        Ok(())
    }
}
