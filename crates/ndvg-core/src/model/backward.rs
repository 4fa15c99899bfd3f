//! The backward chain: gradients of a batch accumulated into the model's gradient buffers,
//! and the step-wide terms (total variation, the canonical loss) added once per step.

use super::*;

/// The deformation module, where its gradients go, and whether its grid trains.
#[derive(Clone, Copy)]
struct MotionGrads<'a> {
    module: &'a Deformation,
    grads: &'a Deformation,
    train_grid: bool,
}

/// Points of the static background for [`ModelKernels::add_background_points`]: `n` rows of
/// `geom` (x, y, z, 0) at the times `time`; where `totals` is given, the term's value is added
/// to its [`losses::totals::BG_POINTS`] slot.
#[derive(Clone, Copy)]
pub struct BackgroundBatch<'a> {
    pub geom: &'a GpuTensor,
    pub time: &'a GpuTensor,
    pub n: u32,
    pub totals: Option<&'a GpuTensor>,
}

impl ModelKernels {
    /// Records the backward chain of a step that is one batch: clears the model's gradient
    /// buffers, accumulates the batch's gradients and adds the step-wide terms.
    pub fn backward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        t: &TrainingBatch<'_>,
        b: &StepBuffers,
    ) -> Result<()> {
        self.clear_gradients(enc, t.model)?;
        self.accumulate_backward(ctx, enc, t, b)?;
        self.add_step_terms(ctx, enc, t.model, t.weights)
    }

    /// Zeroes every gradient buffer of `m` (once per step, before its batches' backwards).
    pub fn clear_gradients(&self, enc: &mut wgpu::CommandEncoder, m: &Model) -> Result<()> {
        let g = m.gradients()?;
        if let Some(d) = &g.deformation {
            d.grid.clear(enc);
            enc.clear_buffer(&d.mlp.buffer, 0, None);
        }
        g.density.clear(enc);
        g.canonical_grid.clear(enc);
        if let Some(grad_mlp) = &g.color_mlp {
            enc.clear_buffer(&grad_mlp.buffer, 0, None);
        }
        Ok(())
    }

    /// Workgroup sizes (rows) of the kernels that run over a batch's samples: a device count
    /// of the survivors needs a dispatch record for each.
    pub fn sample_rows_per_group(&self) -> Vec<u32> {
        vec![
            Glue::ROWS_PER_GROUP,
            crate::kernels::grid::WG,
            crate::kernels::encoding::WG,
            self.mlp.rows_per_group(),
        ]
    }

    /// Adds the batch's loss shares (its forward and backward just recorded into `b`) to
    /// `totals`, on the device ([`losses::totals`]): what a logging step reads back, in
    /// place of every ray's and sample's share.
    pub fn sum_losses(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        t: &TrainingBatch<'_>,
        b: &StepBuffers,
        totals: &GpuTensor,
    ) -> Result<()> {
        let (m, w, batch) = (t.model, t.weights, t.batch);
        use losses::totals as slot;
        let rows = batch.rows();
        let n = rows.bound();
        ctx.in_module(modules::LOSSES, || -> Result<()> {
            self.losses.sum_columns(
                ctx,
                enc,
                batch.n_rays,
                crate::shared::rows::RAY_LOSS,
                &b.composite.ray_loss,
                TotalsSlot {
                    totals,
                    slot: slot::PHOTO,
                },
            )?;
            // The per-sample terms are written by the backward, where there are samples.
            if n > 0 && m.deformation.is_some() {
                self.losses.sum_columns(
                    ctx,
                    enc,
                    rows,
                    1,
                    &b.motion.reg_loss,
                    TotalsSlot {
                        totals,
                        slot: slot::DEFORM_REG,
                    },
                )?;
            }
            if n > 0 && w.ptc != 0.0 {
                self.losses.sum_columns(
                    ctx,
                    enc,
                    rows,
                    1,
                    &b.composite.ptc_loss,
                    TotalsSlot {
                        totals,
                        slot: slot::POINT_COLOR,
                    },
                )?;
            }
            // The counts that stayed on the device: the samples, and the coloured ones (the
            // colour MLP's batch; with a colour grid, every sample).
            if let Rows::Device(d) = rows {
                self.rows.add_count(ctx, enc, d, totals, slot::SAMPLES)?;
            }
            if n > 0 && b.color.color_rows.get().is_none() {
                let coloured = match (&m.canonical, rows) {
                    (Canonical::ColorGrid { .. }, Rows::Device(d)) => d,
                    _ => &b.color.color_k,
                };
                self.rows
                    .add_count(ctx, enc, coloured, totals, slot::COLOURED)?;
            }
            Ok(())
        })
    }

    /// Adds the gradients of one batch's losses (its forward just recorded into `b`) to the
    /// model's gradient buffers.
    pub fn accumulate_backward(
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
            target,
            ..
        } = *t;
        let rows = batch.rows();
        let n = rows.bound();
        let g = m.gradients()?;
        b.check_serves(m, "ModelKernels::accumulate_backward")?;
        if !b.gradients {
            return Err(crate::NdvgError::invalid(
                "ModelKernels::accumulate_backward",
                "inference buffers hold no gradients",
            ));
        }
        if n > 0 {
            ctx.in_module(modules::COMPOSITING_BACKWARD, || {
                let grads = CompositeGrads {
                    rays: &b.composite.ray_grad,
                    weights: None,
                    samples: &b.composite.comp_grad,
                };
                self.compositor.backward(
                    ctx,
                    enc,
                    b.composite_input(s, batch),
                    b.composited(),
                    grads,
                )
            })?;
            // The gradient to x' leads to a parameter only through the deformation module.
            let motion = m.deformation.as_ref().zip(g.deformation.as_ref());
            let grad_warped = motion.map(|_| &b.motion.grad_warped);
            if let Some(gw) = grad_warped {
                enc.clear_buffer(&gw.buffer, 0, None);
            }
            let warped = MatrixView::dense(&b.composite.warped, 3);
            let thres = if matches!(m.canonical, Canonical::FeatureMlp { .. }) {
                w.color_thres
            } else {
                0.0
            };
            if w.ptc != 0.0 {
                ctx.in_module(modules::LOSSES, || {
                    self.losses.ptc_backward(
                        ctx,
                        enc,
                        rows,
                        scope,
                        PtcTerm {
                            weight: w.ptc,
                            threshold: thres,
                        },
                        PtcBuffers {
                            sample_ray: &batch.sample_ray,
                            target,
                            comp: &b.composite.comp,
                            sample_out: &b.composite.sample_out,
                            comp_grad: &b.composite.comp_grad,
                            loss: &b.composite.ptc_loss,
                        },
                    )
                })?;
            }
            ctx.in_module(modules::COMPOSITING_BACKWARD, || {
                self.glue.color_backward(
                    ctx,
                    enc,
                    rows,
                    &b.composite.comp,
                    &b.composite.comp_grad,
                    &b.composite.grad_color_raw,
                )
            })?;
            match &m.canonical {
                Canonical::ColorGrid { grid } => {
                    ctx.in_module(modules::CANONICAL_GRIDS_BACKWARD, || {
                        self.grid.backward(
                            ctx,
                            enc,
                            grid,
                            warped,
                            rows,
                            GridGrads {
                                values: MatrixView::dense(&b.composite.grad_color_raw, 3),
                                grid: &g.canonical_grid,
                                points: grad_warped,
                            },
                        )
                    })?
                }
                Canonical::FeatureMlp { grid, mlp } => {
                    let grad_mlp = g.color_mlp.as_ref().ok_or_else(|| {
                        crate::NdvgError::invalid(
                            "ModelKernels::accumulate_backward",
                            "a fine model without a colour-MLP gradient buffer",
                        )
                    })?;
                    let k = &b.color.color_k;
                    {
                        let grad_in = |column| {
                            MatrixView::columns(&b.color.grad_color_in, COLOR_GRAD_COLS, column)
                        };
                        ctx.in_module(modules::COLOR_MLP_BACKWARD, || -> Result<()> {
                            self.glue.gather_rows(
                                ctx,
                                enc,
                                k,
                                3,
                                IndexedRows {
                                    idx: &b.color.color_idx,
                                    src: &b.composite.grad_color_raw,
                                    dst: &b.color.grad_raw_k,
                                },
                            )?;
                            let color_raw = MatrixView::dense(&b.color.color_raw, COLOR_RAW);
                            let ws = b.color.color_ws.as_ref().ok_or_else(|| {
                                crate::NdvgError::invalid(
                                    "ModelKernels::accumulate_backward",
                                    "buffers made for a model without a colour MLP",
                                )
                            })?;
                            self.color_mlp.backward(
                                ctx,
                                enc,
                                mlp,
                                k,
                                color_raw,
                                MlpGrads {
                                    output: MatrixView::dense(&b.color.grad_raw_k, 3),
                                    input: Some(grad_in(0)),
                                    params: grad_mlp,
                                    workspace: ws,
                                },
                            )
                        })?;
                        let warped_k = MatrixView::dense(&b.color.warped_k, 3);
                        let grad_warped_k = grad_warped.map(|_| &b.color.grad_warped_k);
                        if let Some(gk) = grad_warped_k {
                            enc.clear_buffer(&gk.buffer, 0, None);
                        }
                        ctx.in_module(modules::CANONICAL_GRIDS_BACKWARD, || {
                            self.grid.backward(
                                ctx,
                                enc,
                                grid,
                                warped_k,
                                k,
                                GridGrads {
                                    values: grad_in(0),
                                    grid: &g.canonical_grid,
                                    points: grad_warped_k,
                                },
                            )
                        })?;
                        if let (Some(gk), Some(gw)) = (grad_warped_k, grad_warped) {
                            ctx.in_module(modules::COLOR_MLP_BACKWARD, || -> Result<()> {
                                let grads = EncodingGrads {
                                    output: grad_in(FEATURE_CHANNELS),
                                    input: MatrixView::dense(gk, 3),
                                    accumulate: true,
                                };
                                self.pe
                                    .backward(ctx, enc, k, POS_ENCODING, warped_k, grads)?;
                                self.glue.scatter_add_rows(
                                    ctx,
                                    enc,
                                    k,
                                    3,
                                    IndexedRows {
                                        idx: &b.color.color_idx,
                                        src: gk,
                                        dst: gw,
                                    },
                                )
                            })?;
                        }
                    }
                }
            }
            ctx.in_module(modules::CANONICAL_GRIDS_BACKWARD, || {
                self.grid.backward(
                    ctx,
                    enc,
                    &m.density,
                    warped,
                    rows,
                    GridGrads {
                        values: MatrixView::columns(&b.composite.comp_grad, SAMPLE_GRAD, 0),
                        grid: &g.density,
                        points: grad_warped,
                    },
                )
            })?;
            let Some((d, gd)) = motion else {
                return Ok(());
            };
            ctx.in_module(modules::DEFORM_MLP_BACKWARD, || {
                self.glue.warp_backward(
                    ctx,
                    enc,
                    rows,
                    b.deform_rows(d.occlusion),
                    WarpGrads {
                        warped: &b.motion.grad_warped,
                        comp: &b.composite.comp_grad,
                        deform: &b.motion.grad_deform,
                    },
                )
            })?;
            ctx.in_module(modules::LOSSES, || {
                self.losses.deform_regularizers(
                    ctx,
                    enc,
                    rows,
                    scope,
                    DeformRegTerms {
                        slots_per_ray: batch.steps_per_ray,
                        norm_weight: w.deform_norm,
                        canonical_weight: w.canonical,
                    },
                    DeformRegBuffers {
                        sample_time: &b.motion.sample_time,
                        deform: &b.motion.deform_out,
                        grad_deform: &b.motion.grad_deform,
                        reg_loss: &b.motion.reg_loss,
                    },
                )
            })?;
            let motion = MotionGrads {
                module: d,
                grads: gd,
                train_grid: w.deform_grid,
            };
            self.deformation_backward(ctx, enc, motion, &batch.sample_geom, rows, b)?;
        }
        Ok(())
    }

    /// The deformation module's backward for `n` points (rows of `geom`, their forward in
    /// `b`) from the gradient in `b.motion.grad_deform`: adds to the MLP's gradient and, where the
    /// deformation grid trains, through the MLP's input to the grid's.
    fn deformation_backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        motion: MotionGrads<'_>,
        geom: &GpuTensor,
        rows: impl Into<Rows<'r>>,
        b: &StepBuffers,
    ) -> Result<()> {
        let MotionGrads {
            module: d,
            grads: gd,
            train_grid: deform_grid,
        } = motion;
        let rows: Rows = rows.into();
        let mlp_ws = b.motion.mlp_ws.as_ref().ok_or_else(|| {
            crate::NdvgError::invalid(
                "ModelKernels::deformation_backward",
                "buffers made for a model without motion",
            )
        })?;
        ctx.in_module(modules::DEFORM_MLP_BACKWARD, || -> Result<()> {
            // The input gradient leads only to the deformation grid.
            let grad_in = deform_grid.then(|| MatrixView::dense(&b.motion.grad_mlp_in, FEAT_COLS));
            self.mlp.backward(
                ctx,
                enc,
                &d.mlp,
                rows,
                MatrixView::dense(&b.motion.deform_raw, DEFORM_RAW),
                MlpGrads {
                    output: MatrixView::dense(&b.motion.grad_deform, 4),
                    input: grad_in,
                    params: &gd.mlp,
                    workspace: mlp_ws,
                },
            )?;
            if deform_grid {
                let feat = MatrixView::columns(&b.motion.deform_raw, DEFORM_RAW, 0);
                let grads = EncodingGrads {
                    output: MatrixView::dense(&b.motion.grad_mlp_in, FEAT_COLS),
                    input: MatrixView::dense(&b.motion.grad_feat, 4),
                    accumulate: false,
                };
                self.pe
                    .backward(ctx, enc, rows, FEATURE_ENCODING, feat, grads)?;
            }
            Ok(())
        })?;
        if deform_grid {
            ctx.in_module(modules::DEFORM_GRID_BACKWARD, || {
                self.grid.backward(
                    ctx,
                    enc,
                    &d.grid,
                    MatrixView::dense(geom, 4),
                    rows,
                    GridGrads {
                        values: MatrixView::dense(&b.motion.grad_feat, 4),
                        grid: &gd.grid,
                        points: None,
                    },
                )
            })?;
        }
        Ok(())
    }

    /// The background-points term: `w.bg_points` x the mean |dx| (over points and axes) of the
    /// deformation at the points, its gradient added to the deformation module's. It uses
    /// `b` as scratch: record it after the step's batches (and their loss sums).
    pub fn add_background_points(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        w: &LossWeights,
        points: BackgroundBatch<'_>,
        b: &StepBuffers,
    ) -> Result<()> {
        let BackgroundBatch {
            geom,
            time,
            n,
            totals,
        } = points;
        let weight = w.bg_points;
        let (Some(d), Some(gd)) = (&m.deformation, &m.gradients()?.deformation) else {
            return Ok(());
        };
        if n == 0 || weight == 0.0 {
            return Ok(());
        }
        b.check_serves(m, "ModelKernels::add_background_points")?;
        if n > b.capacity || geom.len < 4 * n as usize || time.len < n as usize {
            return Err(crate::NdvgError::invalid(
                "ModelKernels::add_background_points",
                format!(
                    "{n} points exceed buffers for {} samples, {} geometry rows, {} times",
                    b.capacity,
                    geom.len / 4,
                    time.len
                ),
            ));
        }
        enc.copy_buffer_to_buffer(
            &time.buffer,
            0,
            &b.motion.sample_time.buffer,
            0,
            Some(4 * n as u64),
        );
        self.deformation_forward(ctx, enc, d, geom, n, b)?;
        enc.clear_buffer(&b.motion.grad_deform.buffer, 0, Some(16 * n as u64));
        // The norm regulariser over n "rays" of one slot each, at the same weight whatever
        // a point's time: the mean over the points.
        let scope = LossScope {
            rays: n,
            canonical_rays: n,
        };
        ctx.in_module(modules::LOSSES, || {
            self.losses.deform_regularizers(
                ctx,
                enc,
                n,
                &scope,
                DeformRegTerms {
                    slots_per_ray: 1,
                    norm_weight: weight,
                    canonical_weight: weight,
                },
                DeformRegBuffers {
                    sample_time: &b.motion.sample_time,
                    deform: &b.motion.deform_out,
                    grad_deform: &b.motion.grad_deform,
                    reg_loss: &b.motion.reg_loss,
                },
            )
        })?;
        if let Some(totals) = totals {
            ctx.in_module(modules::LOSSES, || {
                self.losses.sum_columns(
                    ctx,
                    enc,
                    n,
                    1,
                    &b.motion.reg_loss,
                    TotalsSlot {
                        totals,
                        slot: losses::totals::BG_POINTS,
                    },
                )
            })?;
        }
        let motion = MotionGrads {
            module: d,
            grads: gd,
            train_grid: w.deform_grid,
        };
        self.deformation_backward(ctx, enc, motion, geom, n, b)
    }

    /// The gradient terms of a step that do not depend on its rays (the deformation grid's
    /// total variation), added once per step.
    pub fn add_step_terms(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        w: &LossWeights,
    ) -> Result<()> {
        if let (Some(d), Some(gd)) = (&m.deformation, &m.gradients()?.deformation) {
            if w.deform_tv != 0.0 && w.deform_grid {
                ctx.in_module(modules::DEFORM_GRID_BACKWARD, || {
                    self.tv.add_grad(ctx, enc, &d.grid, &gd.grid, w.deform_tv)
                })?;
            }
        }
        Ok(())
    }
}
