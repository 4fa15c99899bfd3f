//! The window's panels: the side panel's controls, the run and model information, and the
//! views in the middle, drawn from the app's state each pass.

use super::*;

impl ViewerApp {
    pub(super) fn controls(&mut self, ui: &mut egui::Ui) {
        ui.heading("ndvg-viewer");
        ui.horizontal(|ui| {
            path_field(ui, "path", &mut self.open_path);
            if ui.button("Open").clicked() {
                self.open(PathBuf::from(self.open_path.trim()));
            }
            if ui.button("Browse...").clicked() {
                self.browser = Some(FileBrowser::new(std::path::Path::new(
                    self.open_path.trim(),
                )));
            }
        });
        ui.small("or drop a checkpoint or run folder on the window");
        if let Some(p) = &self.opening {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label(format!("opening {}", p.display()));
            });
        }
        let mut dismiss = false;
        for e in &self.errors {
            // Errors wrap: every word of them matters.
            ui.add(
                egui::Label::new(
                    egui::RichText::new(e).color(egui::Color32::from_rgb(220, 80, 60)),
                )
                .wrap(),
            );
        }
        if !self.errors.is_empty() && ui.small_button("dismiss").clicked() {
            dismiss = true;
        }
        if dismiss {
            self.errors.clear();
        }
        self.run_panel(ui);
        let Some(state) = &mut self.state else { return };
        ui.separator();
        ui.label("Time");
        let mut t = state.time;
        if ui
            .add(egui::Slider::new(&mut t, 0.0..=1.0).text("t"))
            .changed()
        {
            state.set_time(t);
        }
        ui.horizontal(|ui| {
            if ui
                .button("|<")
                .on_hover_text("previous training time (,)")
                .clicked()
            {
                state.step_training_time(false);
            }
            if ui
                .button(if state.playing { "pause" } else { "play" })
                .on_hover_text("space")
                .clicked()
            {
                state.playing = !state.playing;
            }
            if ui
                .button(">|")
                .on_hover_text("next training time (.)")
                .clicked()
            {
                state.step_training_time(true);
            }
            ui.checkbox(&mut state.looping, "loop");
        });
        ui.add(
            egui::Slider::new(&mut state.speed, 0.01..=2.0)
                .logarithmic(true)
                .text("speed (t/s)"),
        );
        match state.nearest_training_time() {
            Some((k, tk)) => ui.label(format!(
                "t = {:.4}; nearest training frame #{k} (t = {tk:.4})",
                state.time
            )),
            None => ui.label(format!("t = {:.4}", state.time)),
        };
        ui.separator();
        ui.label("Show");
        egui::ComboBox::from_id_salt("channel")
            .selected_text(state.channel.name())
            .show_ui(ui, |ui| {
                for c in Channel::ALL {
                    ui.selectable_value(&mut state.channel, c, c.name());
                }
            });
        ui.checkbox(&mut state.canonical, "canonical space (deformation off)");
        ui.separator();
        ui.label("Camera");
        let mut fov = state.orbit.fov_y.to_degrees();
        if ui
            .add(egui::Slider::new(&mut fov, 10.0..=120.0).text("field of view"))
            .changed()
        {
            state.unsnap();
            state.orbit.fov_y = fov.to_radians();
        }
        if let Some(info) = &self.info {
            if !info.cameras.is_empty() {
                ui.horizontal(|ui| {
                    egui::ComboBox::from_id_salt("split")
                        .selected_text(self.snap_split.name())
                        .show_ui(ui, |ui| {
                            for k in [SplitKind::Train, SplitKind::Val, SplitKind::Test] {
                                ui.selectable_value(&mut self.snap_split, k, k.name());
                            }
                        });
                    let n = info
                        .cameras
                        .iter()
                        .filter(|c| c.split == self.snap_split)
                        .count();
                    ui.add(
                        egui::DragValue::new(&mut self.snap_index).range(0..=n.saturating_sub(1)),
                    );
                    if ui
                        .button("snap")
                        .on_hover_text("view from this dataset camera at its frame's time")
                        .clicked()
                    {
                        if let Some(c) = info
                            .cameras
                            .iter()
                            .find(|c| c.split == self.snap_split && c.index == self.snap_index)
                        {
                            state.snap(Snapped {
                                split: c.split,
                                index: c.index,
                                camera: c.camera,
                                time: c.time,
                            });
                        }
                    }
                });
            }
        }
        match &state.snapped {
            Some(s) => ui.label(format!(
                "at {} camera {} (t = {:.4})",
                s.split.name(),
                s.index,
                s.time
            )),
            None => ui.label(format!(
                "orbit: distance {:.2}, {}x{}",
                state.orbit.distance, state.size.0, state.size.1
            )),
        };
        ui.small("drag: orbit; right or middle drag (or shift): pan; wheel: zoom; arrows, +/-");
        ui.separator();
        ui.horizontal(|ui| {
            path_field(ui, "image", &mut self.save_path);
            if ui.button("Save PNG").clicked() {
                self.save_view();
            }
        });
        ui.horizontal(|ui| {
            path_field(ui, "folder", &mut self.sweep_dir);
            ui.add(
                egui::DragValue::new(&mut self.sweep_frames)
                    .range(2..=1000)
                    .suffix(" frames"),
            );
        });
        ui.horizontal(|ui| {
            egui::ComboBox::from_id_salt("sweep kind").selected_text(self.sweep_kind.name()).show_ui(ui, |ui| {
                for k in SweepKind::ALL {
                    ui.selectable_value(&mut self.sweep_kind, k, k.name());
                }
            });
            if ui.button("Export sweep").on_hover_text("frames from this view (over t in [0, 1], one turn around the target, or both) to the folder, and an MP4 where ffmpeg is installed").clicked() {
                self.export_sweep();
            }
        });
        ui.horizontal(|ui| {
            path_field(ui, "mesh", &mut self.mesh_path);
            ui.add(
                egui::DragValue::new(&mut self.mesh_resolution)
                    .range(8..=512)
                    .suffix(" vertices"),
            );
        });
        if ui.button("Export mesh at this time").on_hover_text("marching cubes on the density at t: a coloured PLY, and the density volume as .npy beside it").clicked() {
            self.export_mesh();
        }
        if !self.status.is_empty() {
            ui.small(&self.status);
        }
        ui.separator();
        self.info_panel(ui);
    }

    /// Queues a sweep from the current view.
    pub(super) fn export_sweep(&mut self) {
        let Some(state) = &self.state else { return };
        let req = SweepRequest {
            path: state.sweep_path(self.sweep_kind, self.sweep_frames),
            canonical: state.canonical,
            out: PathBuf::from(self.sweep_dir.trim()),
        };
        self.status = format!(
            "rendering {} frames to {}...",
            req.path.len(),
            req.out.display()
        );
        self.worker.sweep(req);
    }

    /// Queues the mesh export of the scene at the current time.
    pub(super) fn export_mesh(&mut self) {
        let Some(state) = &self.state else { return };
        let settings = ndvg_core::export::ExportSettings {
            time: state.time,
            resolution: self.mesh_resolution,
            ..Default::default()
        };
        let out = PathBuf::from(self.mesh_path.trim());
        self.status = format!(
            "sampling the scene at t = {:.3} for {}...",
            state.time,
            out.display()
        );
        self.worker.export_mesh(MeshRequest { settings, out });
    }

    /// The followed run: where it is and its curves so far.
    pub(super) fn run_panel(&self, ui: &mut egui::Ui) {
        let Some(f) = &self.follower else { return };
        ui.separator();
        ui.label(format!("Following {}", f.dir.display()));
        match (&self.info, f.points.last()) {
            (None, _) => ui.small("waiting for the run's first checkpoint"),
            (Some(info), Some(p)) => ui.small(format!(
                "showing {} @ {}; the log is at {} {} ({:.0} s)",
                info.stage, info.step, p.stage, p.iteration, p.wall_s
            )),
            (Some(info), None) => ui.small(format!("showing {} @ {}", info.stage, info.step)),
        };
        plot(
            ui,
            "photometric loss (log10)",
            &f.series(|p| p.photo.log10()),
        );
        plot(ui, "batch PSNR (dB)", &f.series(|p| p.psnr));
        let test: Vec<(f64, f64)> = f
            .series(|p| p.test_psnr.unwrap_or(f64::NAN))
            .into_iter()
            .filter(|(_, y)| y.is_finite())
            .collect();
        if !test.is_empty() {
            plot(ui, "test-view PSNR (dB)", &test);
        }
        if let Some(psnr) = f.test_psnr {
            ui.label(format!("test PSNR {psnr:.2} dB"));
        }
    }

    pub(super) fn info_panel(&self, ui: &mut egui::Ui) {
        let Some(info) = &self.info else { return };
        egui::Grid::new("info")
            .num_columns(2)
            .striped(true)
            .show(ui, |ui| {
                // Names in full; values elided to what the panel leaves them.
                let mut row = |k: &str, v: String| {
                    ui.add(egui::Label::new(k).extend());
                    ui.label(v);
                    ui.end_row();
                };
                row(
                    "checkpoint",
                    info.checkpoint
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                );
                row("stage", format!("{} @ iteration {}", info.stage, info.step));
                if let Some(s) = &info.scene_name {
                    row("scene", s.clone());
                }
                for (name, res, ch) in &info.grids {
                    row(name, format!("{}x{}x{} x {ch}", res[0], res[1], res[2]));
                }
                let (lo, hi) = (info.bounds.min, info.bounds.max);
                row(
                    "box",
                    format!(
                        "[{:.2} {:.2} {:.2}] .. [{:.2} {:.2} {:.2}]",
                        lo.x, lo.y, lo.z, hi.x, hi.y, hi.z
                    ),
                );
                row("near / far", format!("{:.2} / {:.2}", info.near, info.far));
                row("time masks", format!("built in {:.1} s", info.time_masks_s));
                for e in &info.effects {
                    let (name, rest) = e.split_once(": ").unwrap_or(("effect", e.as_str()));
                    // The decision and its evidence, elided to the panel (in full on hover).
                    row(name, rest.to_string());
                }
                if let Some(f) = &self.frame {
                    row(
                        "frame",
                        format!(
                            "{}x{}{}",
                            f.view.width,
                            f.view.height,
                            if f.preview { " (preview)" } else { "" }
                        ),
                    );
                    row(
                        "samples per ray",
                        format!("{:.1}", f.view.samples_per_ray()),
                    );
                    if let Some((_, psnr)) = &f.ground_truth {
                        row("PSNR vs dataset", format!("{psnr:.2} dB"));
                    }
                }
                if let Some(s) = self.preview_s {
                    row("preview", format!("{:.0} ms", 1e3 * s));
                }
                if let Some(s) = self.refined_s {
                    row("refined", format!("{:.0} ms", 1e3 * s));
                }
            });
    }

    pub(super) fn viewport(&mut self, ui: &mut egui::Ui) {
        let (Some(tex), Some(state)) = (&self.texture, &mut self.state) else {
            ui.centered_and_justified(|ui| {
                ui.label(if self.opening.is_some() {
                    "opening..."
                } else {
                    "no checkpoint open"
                })
            });
            return;
        };
        let camera = state.camera();
        let avail = ui.available_size();
        let n_images = if self.truth.is_some() { 2.0 } else { 1.0 };
        let spacing = ui.spacing().item_spacing.x * (n_images - 1.0);
        let fit = ((avail.x - spacing) / n_images / camera.width as f32)
            .min(avail.y / camera.height as f32)
            .max(0.1);
        let size = egui::vec2(camera.width as f32, camera.height as f32) * fit;
        ui.horizontal(|ui| {
            let response =
                ui.add(egui::Image::new((tex.id(), size)).sense(egui::Sense::click_and_drag()));
            let mut drawn = response.rect;
            if let Some(t) = &self.truth {
                drawn = drawn.union(
                    ui.add(egui::Image::new((t.id(), size)))
                        .on_hover_text("the dataset's image of this camera and time")
                        .rect,
                );
            }
            self.views_rect = Some(drawn);
            let d = response.drag_delta();
            if d != egui::Vec2::ZERO {
                state.unsnap();
                let pan = response.dragged_by(egui::PointerButton::Secondary)
                    || response.dragged_by(egui::PointerButton::Middle)
                    || ui.input(|i| i.modifiers.shift);
                if pan {
                    state.orbit.pan(-d.x / size.y, d.y / size.y);
                } else {
                    state.orbit.orbit(-d.x * 0.01, d.y * 0.01);
                }
            }
            if response.hovered() {
                let scroll = ui.input(|i| i.smooth_scroll_delta.y);
                if scroll != 0.0 {
                    state.unsnap();
                    state.orbit.zoom((-scroll * 0.002).exp());
                }
            }
        });
    }
}

/// A labelled one-line text field (the label is also its accessible name).
pub(super) fn path_field(ui: &mut egui::Ui, label: &str, value: &mut String) -> egui::Response {
    let l = ui.label(label);
    ui.add(egui::TextEdit::singleline(value).desired_width(170.0))
        .labelled_by(l.id)
}

/// A small line plot of `points` (x, y), with its title and last value.
pub(super) fn plot(ui: &mut egui::Ui, title: &str, points: &[(f64, f64)]) {
    let (rect, _) = ui.allocate_exact_size(
        egui::vec2(ui.available_width().max(100.0), 70.0),
        egui::Sense::hover(),
    );
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 2.0, ui.visuals().extreme_bg_color);
    let pts: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let colour = ui.visuals().text_color();
    let last = pts
        .last()
        .map_or(String::new(), |(_, y)| format!(": {y:.3}"));
    painter.text(
        rect.left_top() + egui::vec2(4.0, 2.0),
        egui::Align2::LEFT_TOP,
        format!("{title}{last}"),
        egui::FontId::proportional(11.0),
        colour,
    );
    if pts.len() < 2 {
        return;
    }
    let (x0, x1) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| {
            (a.min(*x), b.max(*x))
        });
    let (y0, y1) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, y)| {
            (a.min(*y), b.max(*y))
        });
    let inner = rect
        .shrink2(egui::vec2(4.0, 6.0))
        .with_min_y(rect.top() + 16.0);
    let at = |(x, y): (f64, f64)| {
        let u = ((x - x0) / (x1 - x0).max(1e-12)) as f32;
        let v = ((y - y0) / (y1 - y0).max(1e-12)) as f32;
        egui::pos2(
            inner.left() + u * inner.width(),
            inner.bottom() - v * inner.height(),
        )
    };
    painter.add(egui::Shape::line(
        pts.iter().map(|&p| at(p)).collect(),
        egui::Stroke::new(1.5, egui::Color32::from_rgb(90, 170, 240)),
    ));
}
