//! The window: controls on the left, the render (and the dataset image it is compared with)
//! in the middle. Every image comes from the render thread ([`crate::worker`]); this side
//! only turns input into [`ViewerState`] changes and frames into textures.

use std::path::PathBuf;
use std::sync::Arc;

use eframe::egui;
use ndvg_core::data::SplitKind;
use ndvg_core::render::{Channel, ChannelScale};

use crate::browser::FileBrowser;
use crate::run::RunFollower;
use crate::state::{RenderRequest, Snapped, SweepKind, ViewerState};
use crate::worker::{
    Frame, MeshRequest, OpenRequest, RenderWorker, SessionInfo, SweepRequest, WorkerEvent,
};

/// Choices from the command line, applied once the checkpoint is open.
#[derive(Clone, Debug, Default)]
pub struct Startup {
    pub time: Option<f32>,
    /// A dataset camera to start from.
    pub camera: Option<(SplitKind, usize)>,
    /// The free camera's resolution.
    pub size: Option<(u32, u32)>,
    /// Draw one refined frame, save the window to this file, and quit.
    pub screenshot: Option<PathBuf>,
}

pub struct ViewerApp {
    worker: RenderWorker,
    startup: Startup,
    info: Option<SessionInfo>,
    state: Option<ViewerState>,
    last_sent: Option<RenderRequest>,
    frame: Option<Frame>,
    /// The channel and request the texture shows.
    shown: Option<(Channel, RenderRequest, bool)>,
    texture: Option<egui::TextureHandle>,
    truth: Option<egui::TextureHandle>,
    opening: Option<PathBuf>,
    open_path: String,
    save_path: String,
    snap_split: SplitKind,
    snap_index: usize,
    /// Latest seconds per preview and per refined frame.
    preview_s: Option<f64>,
    refined_s: Option<f64>,
    errors: Vec<String>,
    status: String,
    screenshot_state: ScreenshotState,
    /// Filled by the screenshot callback.
    screenshot_outcome: Arc<std::sync::Mutex<Option<Result<PathBuf, String>>>>,
    /// The scene folder given on the command line (kept for reloads).
    data: Option<PathBuf>,
    /// A run folder being followed: its newest checkpoint is reopened as it is written.
    follower: Option<RunFollower>,
    /// The next open replaces the model under the current view instead of resetting it.
    keep_view: bool,
    sweep_dir: String,
    sweep_frames: u32,
    sweep_kind: SweepKind,
    mesh_path: String,
    mesh_resolution: u32,
    /// The in-window file browser, while open.
    browser: Option<FileBrowser>,
    /// Where the last pass drew the views (the render and the dataset image).
    views_rect: Option<egui::Rect>,
}

#[derive(Clone, Debug, PartialEq)]
enum ScreenshotState {
    None,
    Waiting,
    Requested,
    Done(Result<PathBuf, String>),
}

impl ViewerApp {
    /// Opens `open.path`: a checkpoint, or a run folder that is then followed (its newest
    /// checkpoint, reopened under the same view whenever a newer one is written).
    pub fn new(worker: RenderWorker, open: OpenRequest, startup: Startup) -> Self {
        let open_path = open.path.display().to_string();
        let follower = open.path.is_dir().then(|| RunFollower::new(&open.path));
        let opening = if follower.is_none() {
            let p = open.path.clone();
            worker.open(open.clone());
            Some(p)
        } else {
            None
        };
        let screenshot_state = if startup.screenshot.is_some() {
            ScreenshotState::Waiting
        } else {
            ScreenshotState::None
        };
        Self {
            worker,
            startup,
            info: None,
            state: None,
            last_sent: None,
            frame: None,
            shown: None,
            texture: None,
            truth: None,
            opening,
            open_path,
            save_path: "view.png".into(),
            snap_split: SplitKind::Test,
            snap_index: 0,
            preview_s: None,
            refined_s: None,
            errors: Vec::new(),
            status: String::new(),
            screenshot_state,
            screenshot_outcome: Arc::default(),
            data: open.data,
            follower,
            keep_view: false,
            sweep_dir: "sweep".into(),
            sweep_frames: 48,
            sweep_kind: SweepKind::Time,
            mesh_path: "scene.ply".into(),
            mesh_resolution: ndvg_core::export::ExportSettings::default().resolution,
            browser: None,
            views_rect: None,
        }
    }

    /// Where the `--screenshot` callback leaves its outcome (for the caller to read after
    /// the window closes).
    pub fn with_outcome(
        mut self,
        outcome: Arc<std::sync::Mutex<Option<Result<PathBuf, String>>>>,
    ) -> Self {
        self.screenshot_outcome = outcome;
        self
    }

    /// Whether a `--screenshot` run has finished (and how).
    pub fn screenshot_result(&self) -> Option<&Result<PathBuf, String>> {
        match &self.screenshot_state {
            ScreenshotState::Done(r) => Some(r),
            _ => None,
        }
    }

    fn open(&mut self, path: PathBuf) {
        self.follower = path.is_dir().then(|| RunFollower::new(&path));
        self.keep_view = false;
        if self.follower.is_none() {
            self.opening = Some(path.clone());
            self.worker.open(OpenRequest { path, data: None });
        }
    }

    /// Following a run: opens its newest checkpoint when a newer one is written.
    fn follow(&mut self, ctx: &egui::Context) {
        let Some(f) = &mut self.follower else { return };
        if let Some(path) = f.poll(false) {
            // The first checkpoint sets the view up; later ones keep it.
            self.keep_view = self.state.is_some();
            self.opening = Some(path.clone());
            self.worker.open(OpenRequest {
                path,
                data: self.data.clone(),
            });
        }
        ctx.request_repaint_after(std::time::Duration::from_secs(2));
    }

    fn on_opened(&mut self, info: SessionInfo) {
        if self.keep_view {
            if let Some(state) = &mut self.state {
                state.training_times =
                    ViewerState::new(&state.camera(), info.training_times()).training_times;
                self.info = Some(info);
                self.opening = None;
                // The same view of the newer model.
                self.last_sent = None;
                return;
            }
        }
        let (camera, dataset) = info.initial_camera();
        let mut state = ViewerState::new(&camera, info.training_times());
        if let Some(c) = dataset {
            state.snap(Snapped {
                split: c.split,
                index: c.index,
                camera: c.camera,
                time: c.time,
            });
        }
        let startup = self.startup.clone();
        if let Some((split, index)) = startup.camera {
            match info
                .cameras
                .iter()
                .find(|c| c.split == split && c.index == index)
            {
                Some(c) => state.snap(Snapped {
                    split,
                    index,
                    camera: c.camera,
                    time: c.time,
                }),
                None => self.errors.push(format!(
                    "--camera {}:{index}: the scene has no such camera",
                    split.name()
                )),
            }
        }
        // The camera selector names the start camera even when --size frees it.
        if let Some(s) = &state.snapped {
            (self.snap_split, self.snap_index) = (s.split, s.index);
        }
        let own_size = |s: &Snapped| (s.camera.width, s.camera.height);
        if let Some(size) = startup
            .size
            .filter(|&z| state.snapped.as_ref().map(own_size) != Some(z))
        {
            if let Some(s) = &state.snapped {
                log::info!(
                    "--size {}x{}: the free camera from {} {}'s pose (the dataset image is {}x{})",
                    size.0,
                    size.1,
                    s.split.name(),
                    s.index,
                    s.camera.width,
                    s.camera.height
                );
            }
            state.unsnap();
            state.size = size;
        }
        if let Some(t) = startup.time {
            state.set_time(t);
        }
        if self.startup.screenshot.is_some() {
            // One refined frame is all a screenshot needs.
            state.preview_scale = 1.0;
        }
        self.errors.extend(info.warnings.iter().cloned());
        self.state = Some(state);
        self.info = Some(info);
        self.opening = None;
        self.last_sent = None;
        self.frame = None;
        self.shown = None;
    }

    fn handle_events(&mut self) {
        while let Ok(event) = self.worker.events.try_recv() {
            match event {
                WorkerEvent::Opened(info) => self.on_opened(*info),
                WorkerEvent::Frame(f) => {
                    if f.preview {
                        self.preview_s = Some(f.render_s);
                    } else {
                        self.refined_s = Some(f.render_s);
                    }
                    self.frame = Some(*f);
                }
                WorkerEvent::MeshExported {
                    ply,
                    volume,
                    vertices,
                    triangles,
                } => {
                    self.status = format!(
                        "{vertices} vertices, {triangles} triangles in {}; density volume in {}",
                        ply.display(),
                        volume.display()
                    );
                }
                WorkerEvent::Exported { dir, frames, video } => {
                    self.status = match video {
                        Ok(v) => {
                            format!("{frames} frames in {} and {}", dir.display(), v.display())
                        }
                        Err(why) => format!("{frames} frames in {} ({why})", dir.display()),
                    };
                }
                WorkerEvent::Error(e) => {
                    self.opening = None;
                    self.errors.push(e);
                }
            }
        }
    }

    /// Uploads the frame as a texture where it or the channel changed.
    fn update_textures(&mut self, ctx: &egui::Context) {
        let (Some(f), Some(state), Some(info)) = (&self.frame, &self.state, &self.info) else {
            return;
        };
        let key = (state.channel, f.request, f.preview);
        if self.shown == Some(key) {
            return;
        }
        let scale = ChannelScale {
            near: info.near,
            far: info.far,
            motion_peak: None,
        };
        let size = [f.view.width as usize, f.view.height as usize];
        let image = egui::ColorImage::from_rgba_unmultiplied(
            size,
            &f.view.channel_rgba(state.channel, &scale),
        );
        let options = egui::TextureOptions::LINEAR;
        match &mut self.texture {
            Some(t) => t.set(image, options),
            None => self.texture = Some(ctx.load_texture("render", image, options)),
        }
        self.truth = f.ground_truth.as_ref().map(|(rgb, _)| {
            let bytes: Vec<u8> = rgb
                .chunks_exact(3)
                .flat_map(|c| {
                    [c[0], c[1], c[2]]
                        .map(ndvg_core::render::images::unit_to_u8)
                        .into_iter()
                        .chain([255])
                })
                .collect();
            ctx.load_texture(
                "ground truth",
                egui::ColorImage::from_rgba_unmultiplied(size, &bytes),
                options,
            )
        });
        self.shown = Some(key);
    }

    fn request_render(&mut self) {
        let Some(state) = &self.state else { return };
        let req = state.request(false);
        if self
            .last_sent
            .is_none_or(|last| !last.same_image(&req) || last.compare != req.compare)
        {
            self.worker.render(req);
            self.last_sent = Some(req);
        }
    }

    fn save_view(&mut self) {
        let Some(f) = &self.frame else { return };
        let (Some(state), Some(info)) = (&self.state, &self.info) else {
            return;
        };
        let scale = ChannelScale {
            near: info.near,
            far: info.far,
            motion_peak: None,
        };
        let rgba = f.view.channel_rgba(state.channel, &scale);
        let path = PathBuf::from(&self.save_path);
        self.status = match image::RgbaImage::from_raw(f.view.width, f.view.height, rgba)
            .map(|img| img.save(&path))
        {
            Some(Ok(())) => format!(
                "saved {} ({}x{})",
                path.display(),
                f.view.width,
                f.view.height
            ),
            Some(Err(e)) => format!("could not write {}: {e}", path.display()),
            None => "the frame's size does not match its pixels".into(),
        };
    }

    fn controls(&mut self, ui: &mut egui::Ui) {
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
    fn export_sweep(&mut self) {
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
    fn export_mesh(&mut self) {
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
    fn run_panel(&self, ui: &mut egui::Ui) {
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

    fn info_panel(&self, ui: &mut egui::Ui) {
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

    fn viewport(&mut self, ui: &mut egui::Ui) {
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

    fn keys(&mut self, ctx: &egui::Context) {
        let Some(state) = &mut self.state else { return };
        if ctx.egui_wants_keyboard_input() {
            return;
        }
        ctx.input(|i| {
            use egui::Key;
            let step = 0.05;
            let moves = [
                (Key::ArrowLeft, step, 0.0),
                (Key::ArrowRight, -step, 0.0),
                (Key::ArrowUp, 0.0, step),
                (Key::ArrowDown, 0.0, -step),
            ];
            for (key, dy, dp) in moves {
                if i.key_down(key) {
                    state.unsnap();
                    state.orbit.orbit(dy, dp);
                }
            }
            for (key, f) in [(Key::Plus, 0.97), (Key::Equals, 0.97), (Key::Minus, 1.03)] {
                if i.key_down(key) {
                    state.unsnap();
                    state.orbit.zoom(f);
                }
            }
            if i.key_pressed(Key::Space) {
                state.playing = !state.playing;
            }
            if i.key_pressed(Key::Comma) {
                state.step_training_time(false);
            }
            if i.key_pressed(Key::Period) {
                state.step_training_time(true);
            }
        });
    }

    /// `--screenshot`: once a refined frame is on screen, captures the window, saves it and
    /// closes.
    fn screenshot(&mut self, ctx: &egui::Context) {
        let Some(path) = self.startup.screenshot.clone() else {
            return;
        };
        match &self.screenshot_state {
            ScreenshotState::Waiting if self.shown.is_some_and(|(_, _, preview)| !preview) => {
                let (outcome, ctx2) = (self.screenshot_outcome.clone(), ctx.clone());
                ctx.request_screenshot(move |image: Arc<egui::ColorImage>| {
                    let [w, h] = image.size;
                    let bytes: Vec<u8> = image.pixels.iter().flat_map(|c| c.to_array()).collect();
                    let result = match image::RgbaImage::from_raw(w as u32, h as u32, bytes)
                        .map(|img| img.save(&path))
                    {
                        Some(Ok(())) => Ok(path),
                        Some(Err(e)) => Err(format!("writing {}: {e}", path.display())),
                        None => Err("the screenshot's size does not match its pixels".into()),
                    };
                    if let Ok(mut o) = outcome.lock() {
                        *o = Some(result);
                    }
                    ctx2.request_repaint();
                });
                self.screenshot_state = ScreenshotState::Requested;
                ctx.request_repaint();
            }
            ScreenshotState::Requested => {
                if let Some(result) = self.screenshot_outcome.lock().ok().and_then(|o| o.clone()) {
                    match &result {
                        Ok(p) => eprintln!("screenshot -> {}", p.display()),
                        Err(e) => eprintln!("screenshot failed: {e}"),
                    }
                    self.screenshot_state = ScreenshotState::Done(result);
                    ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                }
                ctx.request_repaint();
            }
            _ => {}
        }
    }
}

impl ViewerApp {
    /// Everything of a frame but drawing: events from the render thread, dropped files,
    /// the followed run, keys, playback, textures.
    pub fn logic_pass(&mut self, ctx: &egui::Context) {
        self.handle_events();
        let dropped: Option<PathBuf> = ctx.input(|i| {
            i.raw
                .dropped_files
                .iter()
                .map(|f| f.path().to_path_buf())
                .find(|p| !p.as_os_str().is_empty())
        });
        if let Some(p) = dropped {
            self.open_path = p.display().to_string();
            self.open(p);
        }
        self.follow(ctx);
        self.keys(ctx);
        let dt = ctx.input(|i| i.stable_dt).min(0.1);
        if let Some(state) = &mut self.state {
            if state.advance(dt) {
                ctx.request_repaint();
            }
        }
        self.update_textures(ctx);
        self.screenshot(ctx);
    }

    /// Draws the interface (and sends the render its view asks for).
    pub fn draw(&mut self, ui: &mut egui::Ui) {
        if let Some(browser) = &mut self.browser {
            let mut open = true;
            let chosen = browser.show(ui.ctx(), &mut open);
            if let Some(path) = chosen {
                self.open_path = path.display().to_string();
                self.open(path);
                open = false;
            }
            if !open {
                self.browser = None;
            }
        }
        // The panel keeps its width (the user drags its edge, within a share of the window)
        // and elides long lines to it, in full on hover: the views take the rest.
        let widest = (ui.available_width() * SIDE_PANEL_MAX_SHARE).max(SIDE_PANEL_MIN);
        egui::Panel::left("controls")
            .resizable(true)
            .default_size(SIDE_PANEL_WIDTH.min(widest))
            .size_range(SIDE_PANEL_MIN..=widest)
            .show(ui, |ui| {
                ui.style_mut().wrap_mode = Some(egui::TextWrapMode::Truncate);
                egui::ScrollArea::vertical()
                    .auto_shrink([false, true])
                    .show(ui, |ui| self.controls(ui));
            });
        egui::CentralPanel::default().show(ui, |ui| self.viewport(ui));
        // After the input of this pass has moved the state.
        self.request_render();
    }

    /// Where the last pass drew the views (the render, and the dataset's image beside it),
    /// in points; `None` before a frame was shown.
    pub fn views_rect(&self) -> Option<egui::Rect> {
        self.views_rect
    }

    /// Errors shown in the interface.
    pub fn errors(&self) -> &[String] {
        &self.errors
    }

    /// The camera selector's split and index.
    pub fn camera_selector(&self) -> (SplitKind, usize) {
        (self.snap_split, self.snap_index)
    }

    /// The view's state, once a checkpoint is open.
    pub fn view_state(&self) -> Option<&ViewerState> {
        self.state.as_ref()
    }
}

impl eframe::App for ViewerApp {
    fn logic(&mut self, ctx: &egui::Context, _frame: &mut eframe::Frame) {
        self.logic_pass(ctx);
    }

    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.draw(ui);
    }
}

/// The side panel's width when the viewer opens, the least it may be dragged to, and the
/// largest share of the window it may take (pixels, pixels, fraction).
pub const SIDE_PANEL_WIDTH: f32 = 340.0;
pub const SIDE_PANEL_MIN: f32 = 220.0;
pub const SIDE_PANEL_MAX_SHARE: f32 = 0.45;

/// A labelled one-line text field (the label is also its accessible name).
fn path_field(ui: &mut egui::Ui, label: &str, value: &mut String) -> egui::Response {
    let l = ui.label(label);
    ui.add(egui::TextEdit::singleline(value).desired_width(170.0))
        .labelled_by(l.id)
}

/// A small line plot of `points` (x, y), with its title and last value.
fn plot(ui: &mut egui::Ui, title: &str, points: &[(f64, f64)]) {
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
