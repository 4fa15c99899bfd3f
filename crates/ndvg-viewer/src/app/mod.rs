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

mod panels;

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
