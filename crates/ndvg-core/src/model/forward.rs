//! The forward chain of a batch: time, deformation, density at the warped point, colour
//! (the grid, or the MLP on the weighted samples alone), compositing and the losses.

use super::*;

impl ModelKernels {
    /// Records the forward chain and the losses of one batch, as shares of means over its
    /// loss scope.
    pub fn forward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        t: &TrainingBatch<'_>,
        b: &StepBuffers,
    ) -> Result<()> {
        let TrainingBatch {
            model: m,
            composite: s,
            weights: w,
            scope,
            batch,
            ray_time,
            target,
        } = *t;
        let rows = batch.rows();
        let n = rows.bound();
        if n > b.capacity || batch.n_rays > b.max_rays {
            return Err(crate::NdvgError::invalid(
                "ModelKernels::forward",
                format!(
                    "{n} samples / {} rays exceed buffers for {} / {}",
                    batch.n_rays, b.capacity, b.max_rays
                ),
            ));
        }
        let composite = |enc: &mut wgpu::CommandEncoder| {
            ctx.in_module(modules::COMPOSITING, || {
                self.compositor
                    .forward(ctx, enc, b.composite_input(s, batch), b.composited())
            })
        };
        if n > 0 {
            if m.deformation.is_some() {
                ctx.in_module(modules::DEFORM_GRID, || {
                    self.gather_time(ctx, enc, batch, ray_time, b)
                })?;
            }
            self.deform_and_density(ctx, enc, m, &batch.sample_geom, rows, b)?;
            ctx.in_module(modules::CANONICAL_GRIDS, || {
                self.mask_canonical(ctx, enc, m, rows, b)
            })?;
            // The fine stage needs the weights first (they do not depend on colour), to
            // colour only the samples whose weight exceeds the threshold.
            if matches!(m.canonical, Canonical::FeatureMlp { .. }) {
                composite(enc)?;
            }
            self.color_weighted_samples(ctx, enc, m, w.color_thres, batch, b)?;
        }
        composite(enc)?;
        ctx.in_module(modules::LOSSES, || {
            self.losses.ray_losses(
                ctx,
                enc,
                batch.n_rays,
                scope,
                RayLossWeights {
                    background: w.bg,
                    alpha: w.alpha,
                },
                RayLossBuffers {
                    ray_out: &b.composite.ray_out,
                    target,
                    ray_grad: &b.composite.ray_grad,
                    ray_loss: &b.composite.ray_loss,
                },
            )
        })
    }

    /// The deformation module and the density at x' for `n` points (rows of `geom`: x, y, z,
    /// distance) at the times already in `b.motion.sample_time`: fills the MLP input and output,
    /// the warped points, and columns 0 (density), 1 (w_occ) and 5 of the compositor input.
    /// A model without a deformation module takes x' = x (see [`Self::canonical_and_density`]).
    pub fn deform_and_density<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        geom_t: &GpuTensor,
        n: impl Into<Rows<'r>>,
        b: &StepBuffers,
    ) -> Result<()> {
        let n: Rows = n.into();
        b.check_serves(m, "ModelKernels::deform_and_density")?;
        let Some(d) = &m.deformation else {
            return self.canonical_and_density(ctx, enc, m, geom_t, n, b);
        };
        self.deformation_forward(ctx, enc, d, geom_t, n, b)?;
        ctx.in_module(modules::DEFORM_MLP, || {
            self.glue.warp_forward(
                ctx,
                enc,
                n,
                geom_t,
                b.deform_rows(d.occlusion),
                WarpOutput {
                    warped: &b.composite.warped,
                    comp: &b.composite.comp,
                },
            )
        })?;
        self.density_at_warped(ctx, enc, m, n, b)
    }

    /// The deformation module alone for `n` points (rows of `geom`: x, y, z, distance) at the
    /// times in `b.motion.sample_time`: the grid's features, the MLP's input rows and its output
    /// (dx, occlusion logit) in `b.motion.deform_out`.
    pub(crate) fn deformation_forward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        d: &Deformation,
        geom_t: &GpuTensor,
        n: impl Into<Rows<'r>>,
        b: &StepBuffers,
    ) -> Result<()> {
        let n: Rows = n.into();
        let geom = MatrixView::dense(geom_t, 4);
        let raw = |column| MatrixView::columns(&b.motion.deform_raw, DEFORM_RAW, column);
        ctx.in_module(modules::DEFORM_GRID, || -> Result<()> {
            self.grid.forward(ctx, enc, &d.grid, geom, n, raw(0))?;
            self.glue
                .copy_columns(ctx, enc, n, 3, ColumnCopy::rows(geom, raw(DEFORM_CHANNELS)))?;
            self.glue.copy_columns(
                ctx,
                enc,
                n,
                1,
                ColumnCopy::rows(
                    MatrixView::dense(&b.motion.sample_time, 1),
                    raw(DEFORM_CHANNELS + 3),
                ),
            )
        })?;
        ctx.in_module(modules::DEFORM_MLP, || {
            self.mlp.forward(
                ctx,
                enc,
                &d.mlp,
                n,
                MatrixView::dense(&b.motion.deform_raw, DEFORM_RAW),
                MatrixView::dense(&b.motion.deform_out, 4),
            )
        })
    }

    /// The density at x' = x, with w_occ = 1: a model without a deformation module, or any
    /// model seen in its canonical space.
    pub fn canonical_and_density<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        geom_t: &GpuTensor,
        n: impl Into<Rows<'r>>,
        b: &StepBuffers,
    ) -> Result<()> {
        let n: Rows = n.into();
        ctx.in_module(modules::CANONICAL_GRIDS, || {
            self.glue
                .identity_warp(ctx, enc, n, geom_t, &b.composite.warped, &b.composite.comp)
        })?;
        self.density_at_warped(ctx, enc, m, n, b)
    }

    fn density_at_warped<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        n: impl Into<Rows<'r>>,
        b: &StepBuffers,
    ) -> Result<()> {
        let n: Rows = n.into();
        ctx.in_module(modules::CANONICAL_GRIDS, || {
            self.grid.forward(
                ctx,
                enc,
                &m.density,
                MatrixView::dense(&b.composite.warped, 3),
                n,
                MatrixView::columns(&b.composite.comp, SAMPLE_IN, 0),
            )
        })
    }

    /// Canonical-space filtering (fine stage) and the colour of every sample of `batch`
    /// whose weight in `b.composite.sample_out` exceeds `color_thres` (the colour grid colours them
    /// all): the colour columns of `b.composite.comp`, 0 for the rest. The fine stage submits `enc`
    /// and reads back the coloured count once, to size the colour MLP's dispatch.
    pub fn color_weighted_samples(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        color_thres: f32,
        batch: &SampleBatch,
        b: &StepBuffers,
    ) -> Result<()> {
        b.check_serves(m, "ModelKernels::color_weighted_samples")?;
        let module = if matches!(m.canonical, Canonical::ColorGrid { .. }) {
            modules::CANONICAL_GRIDS
        } else {
            modules::COLOR_MLP
        };
        ctx.in_module(module, || {
            self.color_weighted_samples_inner(ctx, enc, m, color_thres, batch, b)
        })
    }

    fn color_weighted_samples_inner(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        color_thres: f32,
        batch: &SampleBatch,
        b: &StepBuffers,
    ) -> Result<()> {
        let rows = batch.rows();
        let n = rows.bound();
        match &m.canonical {
            Canonical::ColorGrid { grid, .. } => {
                self.grid.forward(
                    ctx,
                    enc,
                    grid,
                    MatrixView::dense(&b.composite.warped, 3),
                    rows,
                    MatrixView::columns(&b.composite.comp, SAMPLE_IN, 2),
                )?;
                self.glue.color_forward(ctx, enc, rows, &b.composite.comp)?;
                // Every sample is coloured: as many as there are samples, if the host knows them.
                b.color.color_rows.set(match rows {
                    Rows::Host(n) => Some(n),
                    Rows::Device(_) => None,
                });
            }
            Canonical::FeatureMlp { grid, mlp, .. } => {
                if n > b.color.color_k.capacity {
                    return Err(crate::NdvgError::invalid(
                        "ModelKernels::color_weighted_samples",
                        format!("{n} samples for buffers of {}", b.color.color_k.capacity),
                    ));
                }
                if let Rows::Device(_) = rows {
                    // The compaction runs over every slot: those past the count keep no flag.
                    enc.clear_buffer(&b.color.color_flags.buffer, 0, None);
                }
                self.glue.color_keep_flags(
                    ctx,
                    enc,
                    rows,
                    color_thres,
                    &b.composite.sample_out,
                    &b.color.color_flags,
                )?;
                self.scan.compact(
                    ctx,
                    enc,
                    n,
                    Compaction {
                        flags: &b.color.color_flags,
                        prefix: &b.color.color_prefix,
                        indices: &b.color.color_idx,
                        count: &b.color.color_count,
                    },
                )?;
                // The count k stays on the device: the branch's kernels run over it by
                // indirect dispatch, so the host records on without waiting for it.
                self.rows
                    .record(ctx, enc, &b.color.color_count, &b.color.color_k)?;
                b.color.color_rows.set(None);
                let k = &b.color.color_k;
                // x' of the coloured samples stays in a buffer of its own too: the grid
                // lookup writes k0 into the raw rows, so it cannot read x' there.
                let raw = |column| MatrixView::columns(&b.color.color_raw, COLOR_RAW, column);
                let (warped, warped_k) = (
                    MatrixView::dense(&b.composite.warped, 3),
                    MatrixView::dense(&b.color.warped_k, 3),
                );
                self.glue.copy_columns(
                    ctx,
                    enc,
                    k,
                    3,
                    ColumnCopy::gathered(&b.color.color_idx, warped, warped_k),
                )?;
                self.glue.copy_columns(
                    ctx,
                    enc,
                    k,
                    3,
                    ColumnCopy::rows(warped_k, raw(FEATURE_CHANNELS)),
                )?;
                self.glue.view_dirs(
                    ctx,
                    enc,
                    rows,
                    &batch.sample_ray,
                    &batch.rays,
                    &b.color.view_dir,
                )?;
                self.glue.copy_columns(
                    ctx,
                    enc,
                    k,
                    3,
                    ColumnCopy::gathered(
                        &b.color.color_idx,
                        MatrixView::dense(&b.color.view_dir, 3),
                        raw(FEATURE_CHANNELS + 3),
                    ),
                )?;
                ctx.in_module(modules::CANONICAL_GRIDS, || {
                    self.grid.forward(ctx, enc, grid, warped_k, k, raw(0))
                })?;
                self.color_mlp.forward(
                    ctx,
                    enc,
                    mlp,
                    k,
                    MatrixView::dense(&b.color.color_raw, COLOR_RAW),
                    MatrixView::dense(&b.color.raw_k, 3),
                )?;
                self.glue.scatter_color(
                    ctx,
                    enc,
                    n,
                    k,
                    IndexedRows {
                        idx: &b.color.color_idx,
                        src: &b.color.raw_k,
                        dst: &b.composite.comp,
                    },
                )?;
            }
        }
        Ok(())
    }

    /// The colour of `n` points already deformed by [`Self::deform_and_density`] (x' in
    /// `b.composite.warped`), each seen along its unit direction in `dirs` [n][3]: the compositor's
    /// colour columns of `b.composite.comp`, after the sigmoid. What a scene export colours its mesh
    /// with; no weights or threshold are involved.
    pub fn colors_at(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        n: u32,
        dirs: &GpuTensor,
        b: &StepBuffers,
    ) -> Result<()> {
        b.check_serves(m, "ModelKernels::colors_at")?;
        if n > b.capacity || dirs.len < 3 * n as usize {
            return Err(crate::NdvgError::invalid(
                "ModelKernels::colors_at",
                format!(
                    "{n} points with {} direction floats exceed buffers for {}",
                    dirs.len, b.capacity
                ),
            ));
        }
        let warped = MatrixView::dense(&b.composite.warped, 3);
        match &m.canonical {
            Canonical::ColorGrid { grid, .. } => {
                self.grid.forward(
                    ctx,
                    enc,
                    grid,
                    warped,
                    n,
                    MatrixView::columns(&b.composite.comp, SAMPLE_IN, 2),
                )?;
                self.glue.color_forward(ctx, enc, n, &b.composite.comp)
            }
            Canonical::FeatureMlp { grid, mlp, .. } => {
                let raw = |column| MatrixView::columns(&b.color.color_raw, COLOR_RAW, column);
                self.glue.copy_columns(
                    ctx,
                    enc,
                    n,
                    3,
                    ColumnCopy::rows(warped, raw(FEATURE_CHANNELS)),
                )?;
                self.glue.copy_columns(
                    ctx,
                    enc,
                    n,
                    3,
                    ColumnCopy::rows(MatrixView::dense(dirs, 3), raw(FEATURE_CHANNELS + 3)),
                )?;
                self.grid.forward(ctx, enc, grid, warped, n, raw(0))?;
                self.color_mlp.forward(
                    ctx,
                    enc,
                    mlp,
                    n,
                    MatrixView::dense(&b.color.color_raw, COLOR_RAW),
                    MatrixView::dense(&b.color.raw_k, 3),
                )?;
                // Every point is "coloured": the packed rows are the identity.
                b.color
                    .color_idx
                    .write(ctx, &(0..n).collect::<Vec<u32>>())?;
                self.glue.scatter_color(
                    ctx,
                    enc,
                    n,
                    n,
                    IndexedRows {
                        idx: &b.color.color_idx,
                        src: &b.color.raw_k,
                        dst: &b.composite.comp,
                    },
                )
            }
        }
    }

    /// Warped samples outside the model's box, or (fine stage) in empty voxels of the
    /// canonical mask, get alpha 0.
    pub fn mask_canonical<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        n: impl Into<Rows<'r>>,
        b: &StepBuffers,
    ) -> Result<()> {
        let n: Rows = n.into();
        self.glue.mask_canonical(
            ctx,
            enc,
            n,
            CanonicalRegion {
                bounds: &m.bounds,
                mask: m.canonical_mask.as_ref(),
            },
            &b.composite.warped,
            &b.composite.comp,
        )
    }

    /// Each sample's time from its ray's (`ray_time` [rays]) into `b.motion.sample_time`.
    pub fn gather_time(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        batch: &SampleBatch,
        ray_time: &GpuTensor,
        b: &StepBuffers,
    ) -> Result<()> {
        self.glue.gather_time(
            ctx,
            enc,
            batch.rows(),
            &batch.sample_ray,
            ray_time,
            &b.motion.sample_time,
        )
    }
}
