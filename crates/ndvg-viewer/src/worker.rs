//! The viewer's render thread: it owns the opened model and the library's `Renderer`, and
//! answers the interface's requests with frames, so the interface never waits on the GPU.
//!
//! Requests queue up while a frame renders; the thread takes only the newest. A request
//! with a preview scale below 1 is rendered small first, then at full size unless a newer
//! request has arrived meanwhile (moving the camera or the time shows previews; the image
//! refines once it is still).

use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Receiver, Sender, TryRecvError};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::data::{load_scene, Aabb, Camera, LoadOptions, Scene, SplitKind};
use ndvg_core::export::{scene_at_time, ExportSettings};
use ndvg_core::render::{RenderOptions, RenderedView, Renderer, TimeMaskSettings, TrainedModel};
use ndvg_core::train::TrainConfig;
use ndvg_core::GpuContext;

use crate::state::RenderRequest;

/// What to open: a checkpoint file or a run folder, and the scene folder where the
/// checkpoint's own record is not wanted.
#[derive(Clone, Debug)]
pub struct OpenRequest {
    pub path: PathBuf,
    pub data: Option<PathBuf>,
}

/// One dataset camera: where it is, its frame's time, and its split.
#[derive(Clone, Debug)]
pub struct DatasetCamera {
    pub split: SplitKind,
    pub index: usize,
    pub camera: Camera,
    pub time: f32,
}

/// What the interface shows about an opened checkpoint.
#[derive(Clone, Debug)]
pub struct SessionInfo {
    pub checkpoint: PathBuf,
    pub stage: String,
    pub step: u32,
    /// (name, resolution, channels) of each grid.
    pub grids: Vec<(String, [u32; 3], u32)>,
    pub bounds: Aabb,
    pub near: f32,
    pub far: f32,
    pub scene_name: Option<String>,
    /// Every camera of the scene, when its folder was found.
    pub cameras: Vec<DatasetCamera>,
    /// Seconds the render-time occupancy masks took to build.
    pub time_masks_s: f64,
    /// The effects the model was trained with, each with the evidence of its decision.
    pub effects: Vec<String>,
    /// Things the user should know (a scene folder that did not load, ...).
    pub warnings: Vec<String>,
}

impl SessionInfo {
    pub fn training_times(&self) -> Vec<f32> {
        self.cameras
            .iter()
            .filter(|c| c.split == SplitKind::Train)
            .map(|c| c.time)
            .collect()
    }

    /// Where the view starts: the first test camera, else the first camera, else a view of
    /// the box from outside.
    pub fn initial_camera(&self) -> (Camera, Option<&DatasetCamera>) {
        let first = self
            .cameras
            .iter()
            .find(|c| c.split == SplitKind::Test)
            .or(self.cameras.first());
        match first {
            Some(c) => (c.camera, Some(c)),
            None => {
                let centre = 0.5 * (self.bounds.min + self.bounds.max);
                let eye = centre
                    + 1.5
                        * (self.bounds.max - self.bounds.min).length()
                        * glam::Vec3::new(0.0, -0.9, 0.45).normalize();
                (
                    Camera::look_at(eye, centre, glam::Vec3::Z, 200, 200, 240.0),
                    None,
                )
            }
        }
    }
}

/// A rendered image and what it took.
#[derive(Clone, Debug)]
pub struct Frame {
    pub request: RenderRequest,
    pub view: RenderedView,
    pub preview: bool,
    pub render_s: f64,
    /// The compared frame's image (RGB) and the render's PSNR against it.
    pub ground_truth: Option<(Vec<f32>, f64)>,
}

/// A sweep (cameras and times, e.g. from [`crate::ViewerState::sweep_path`]) to a folder of
/// frames, and an MP4 where ffmpeg is installed.
#[derive(Clone, Debug)]
pub struct SweepRequest {
    /// One (camera, time) per frame (at least 2).
    pub path: Vec<(Camera, f32)>,
    pub canonical: bool,
    pub out: PathBuf,
}

/// The scene at one time as a mesh (PLY) and density volume (`.npy` beside it), as
/// `ndvg-train export` writes them.
#[derive(Clone, Debug)]
pub struct MeshRequest {
    pub settings: ExportSettings,
    pub out: PathBuf,
}

pub enum WorkerEvent {
    Opened(Box<SessionInfo>),
    Frame(Box<Frame>),
    /// A finished sweep: its folder, frame count, and the video, or why there is none.
    Exported {
        dir: PathBuf,
        frames: u32,
        video: Result<PathBuf, String>,
    },
    /// A finished mesh export.
    MeshExported {
        ply: PathBuf,
        volume: PathBuf,
        vertices: usize,
        triangles: usize,
    },
    /// A checkpoint that did not open or a frame that did not render: shown, never fatal.
    Error(String),
}

enum Job {
    Open(OpenRequest),
    Render(RenderRequest),
    Sweep(SweepRequest),
    Mesh(MeshRequest),
}

/// The opened model and what renders it.
struct Session {
    model: TrainedModel,
    scene: Option<Scene>,
}

/// Handle of the render thread (stops it when dropped).
pub struct RenderWorker {
    jobs: Option<Sender<Job>>,
    pub events: Receiver<WorkerEvent>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RenderWorker {
    /// Starts the thread; `notify` runs after every event it sends (an interface's
    /// repaint request).
    pub fn spawn(ctx: Arc<GpuContext>, notify: impl Fn() + Send + 'static) -> Self {
        let (job_tx, job_rx) = channel();
        let (event_tx, event_rx) = channel();
        let thread = std::thread::Builder::new()
            .name("ndvg-viewer render".into())
            .spawn(move || {
                let send = |e: WorkerEvent| {
                    let _ = event_tx.send(e);
                    notify();
                };
                run(&ctx, &job_rx, &send);
            })
            .expect("spawning the render thread");
        Self {
            jobs: Some(job_tx),
            events: event_rx,
            thread: Some(thread),
        }
    }

    pub fn open(&self, req: OpenRequest) {
        self.send(Job::Open(req));
    }

    pub fn render(&self, req: RenderRequest) {
        self.send(Job::Render(req));
    }

    pub fn sweep(&self, req: SweepRequest) {
        self.send(Job::Sweep(req));
    }

    pub fn export_mesh(&self, req: MeshRequest) {
        self.send(Job::Mesh(req));
    }

    fn send(&self, job: Job) {
        if let Some(tx) = &self.jobs {
            // A closed channel means the thread ended; its last event said why.
            let _ = tx.send(job);
        }
    }

    /// Blocks for the next event (tests and headless use).
    pub fn next_event(&self, timeout: std::time::Duration) -> Option<WorkerEvent> {
        self.events.recv_timeout(timeout).ok()
    }
}

impl Drop for RenderWorker {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(ctx: &GpuContext, jobs: &Receiver<Job>, send: &dyn Fn(WorkerEvent)) {
    let mut renderer = match Renderer::new(ctx) {
        Ok(r) => r,
        Err(e) => {
            return send(WorkerEvent::Error(format!(
                "the renderer did not start: {e}"
            )))
        }
    };
    let mut session: Option<Session> = None;
    let mut pending: Option<Job> = None;
    loop {
        let job = match pending.take() {
            Some(j) => j,
            None => match jobs.recv() {
                Ok(j) => j,
                Err(_) => return,
            },
        };
        // Only the newest of the queued renders matters; opens and sweeps are never skipped.
        let job = match job {
            Job::Render(mut req) => loop {
                match jobs.try_recv() {
                    Ok(Job::Render(newer)) => req = newer,
                    Ok(other) => {
                        pending = Some(other);
                        break Job::Render(req);
                    }
                    Err(TryRecvError::Empty) | Err(TryRecvError::Disconnected) => {
                        break Job::Render(req)
                    }
                }
            },
            open => open,
        };
        match job {
            Job::Open(req) => match open(ctx, &req) {
                Ok((s, info)) => {
                    session = Some(s);
                    send(WorkerEvent::Opened(Box::new(info)));
                }
                Err(e) => send(WorkerEvent::Error(format!("{}: {e:#}", req.path.display()))),
            },
            Job::Sweep(req) => {
                let Some(s) = &session else { continue };
                match sweep(ctx, &mut renderer, s, &req) {
                    Ok(video) => send(WorkerEvent::Exported {
                        dir: req.out.clone(),
                        frames: req.path.len() as u32,
                        video,
                    }),
                    Err(e) => send(WorkerEvent::Error(format!(
                        "sweep to {}: {e:#}",
                        req.out.display()
                    ))),
                }
            }
            Job::Mesh(req) => {
                let Some(s) = &session else { continue };
                match export_mesh(ctx, s, &req) {
                    Ok(event) => send(event),
                    Err(e) => send(WorkerEvent::Error(format!(
                        "mesh export to {}: {e:#}",
                        req.out.display()
                    ))),
                }
            }
            Job::Render(req) => {
                let Some(s) = &session else { continue };
                if req.preview_scale < 1.0 {
                    let preview = RenderRequest {
                        camera: req.preview_camera(),
                        ..req
                    };
                    match render(ctx, &mut renderer, s, &preview, true) {
                        Ok(f) => send(WorkerEvent::Frame(Box::new(Frame { request: req, ..f }))),
                        Err(e) => {
                            send(WorkerEvent::Error(format!("rendering: {e:#}")));
                            continue;
                        }
                    }
                    // A newer request replaces the refinement.
                    match jobs.try_recv() {
                        Ok(j) => {
                            pending = Some(j);
                            continue;
                        }
                        Err(TryRecvError::Disconnected) => return,
                        Err(TryRecvError::Empty) => {}
                    }
                }
                let full = RenderRequest {
                    preview_scale: 1.0,
                    ..req
                };
                match render(ctx, &mut renderer, s, &full, false) {
                    Ok(f) => send(WorkerEvent::Frame(Box::new(Frame { request: req, ..f }))),
                    Err(e) => send(WorkerEvent::Error(format!("rendering: {e:#}"))),
                }
            }
        }
    }
}

/// The checkpoint file of `path`: itself, or a run folder's newest.
pub fn checkpoint_of(path: &Path) -> Result<Checkpoint> {
    if path.is_dir() {
        return ndvg_core::train::process::newest_checkpoint(path)?.with_context(|| {
            format!(
                "{} holds no checkpoint (coarse.safetensors, fine.safetensors)",
                path.display()
            )
        });
    }
    Ok(Checkpoint::load(path)?)
}

fn open(ctx: &GpuContext, req: &OpenRequest) -> Result<(Session, SessionInfo)> {
    let ckpt = checkpoint_of(&req.path)?;
    let mut warnings = Vec::new();
    // The scene, for its cameras and images: the folder given, else the one recorded.
    let data = req
        .data
        .clone()
        .or_else(|| ckpt.get_meta("data").ok().map(PathBuf::from));
    let config = ckpt.meta_json::<TrainConfig>("config").ok();
    let downscale = config.as_ref().map_or(8, |c| c.downscale);
    let effects = match &config {
        Some(c) if !c.effects.decisions.is_empty() => c.effects.decisions.clone(),
        Some(c) => vec![format!(
            "large motion: {:?} (d_norm {} / {})",
            c.effects.large_motion, c.coarse.weights.deform_norm, c.fine.weights.deform_norm
        )
        .to_lowercase()],
        None => Vec::new(),
    };
    let scene = match &data {
        Some(d) => match load_scene(d, &LoadOptions { downscale }) {
            // On the background the model was trained with, so the ground truth compares.
            Ok(s) => Some(
                s.with_background(
                    config
                        .as_ref()
                        .map_or(1.0, |c| c.effects.background.level()),
                ),
            ),
            Err(e) => {
                warnings.push(format!(
                    "scene folder {}: {e} (no dataset cameras or ground truth)",
                    d.display()
                ));
                None
            }
        },
        None => {
            warnings.push(
                "the checkpoint records no scene folder (no dataset cameras or ground truth)"
                    .into(),
            );
            None
        }
    };
    let mut model =
        TrainedModel::from_checkpoint(ctx, &ckpt, scene.as_ref().map(|s| (s.near, s.far)))?;
    // As `ndvg-train render` does by default, so the two show the same image.
    let time_masks_s = model.build_time_masks(ctx, &TimeMaskSettings::default())?;
    let m = &model.model;
    let mut grids: Vec<_> = m
        .deformation
        .iter()
        .map(|d| ("deformation".to_string(), d.grid.res, d.grid.channels))
        .collect();
    grids.push(("density".to_string(), m.density.res, m.density.channels));
    let canonical = m.canonical.grid();
    grids.push((
        if m.canonical.mlp().is_some() {
            "features k0"
        } else {
            "colour"
        }
        .to_string(),
        canonical.res,
        canonical.channels,
    ));
    let cameras = scene
        .iter()
        .flat_map(|s| {
            [SplitKind::Train, SplitKind::Val, SplitKind::Test]
                .into_iter()
                .flat_map(move |k| {
                    s.split(k)
                        .frames
                        .iter()
                        .enumerate()
                        .map(move |(i, f)| DatasetCamera {
                            split: k,
                            index: i,
                            camera: f.camera,
                            time: f.time,
                        })
                })
        })
        .collect();
    let sampling = model.geometry.sampling;
    let info = SessionInfo {
        checkpoint: ckpt.path.clone(),
        stage: model.stage.clone(),
        step: model.step,
        grids,
        bounds: m.bounds,
        near: sampling.near,
        far: sampling.far,
        scene_name: scene.as_ref().map(|s| s.name.clone()),
        cameras,
        time_masks_s,
        effects,
        warnings,
    };
    Ok((Session { model, scene }, info))
}

fn render(
    ctx: &GpuContext,
    renderer: &mut Renderer,
    s: &Session,
    req: &RenderRequest,
    preview: bool,
) -> Result<Frame> {
    let t0 = Instant::now();
    let opts = RenderOptions {
        deformation: !req.canonical,
        ..RenderOptions::at(req.time)
    };
    let view = renderer.render(ctx, &s.model.view(), &req.camera, &opts)?;
    let render_s = t0.elapsed().as_secs_f64();
    let ground_truth = match (req.compare, &s.scene) {
        (Some((split, index)), Some(scene)) if !preview => scene
            .split(split)
            .frames
            .get(index)
            .filter(|f| f.rgb.len() == view.rgb.len())
            .map(|f| (f.rgb.clone(), ndvg_core::metrics::psnr(&view.rgb, &f.rgb))),
        _ => None,
    };
    Ok(Frame {
        request: *req,
        view,
        preview,
        render_s,
        ground_truth,
    })
}

/// The mesh and density volume of the open model at the request's time.
fn export_mesh(ctx: &GpuContext, s: &Session, req: &MeshRequest) -> Result<WorkerEvent> {
    if req.out.extension().and_then(|e| e.to_str()) != Some("ply") {
        anyhow::bail!("the mesh is written as PLY: give a path ending in .ply");
    }
    if let Some(dir) = req.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let scene = scene_at_time(ctx, &s.model, &req.settings)?;
    let volume = req.out.with_extension("density.npy");
    scene.write_ply(&req.out)?;
    scene.write_volume(&volume)?;
    Ok(WorkerEvent::MeshExported {
        ply: req.out.clone(),
        volume,
        vertices: scene.mesh.positions.len(),
        triangles: scene.mesh.triangles.len(),
    })
}

/// Renders the sweep's frames to OUT/rgb_NNN.png, then OUT/sweep.mp4 where `ffmpeg` runs
/// (the video's error is a message, not a failed sweep: the frames are written).
fn sweep(
    ctx: &GpuContext,
    renderer: &mut Renderer,
    s: &Session,
    req: &SweepRequest,
) -> Result<Result<PathBuf, String>> {
    if req.path.len() < 2 {
        anyhow::bail!("a sweep needs at least 2 frames, not {}", req.path.len());
    }
    std::fs::create_dir_all(&req.out).with_context(|| format!("creating {}", req.out.display()))?;
    for (i, (camera, time)) in req.path.iter().enumerate() {
        let opts = RenderOptions {
            deformation: !req.canonical,
            ..RenderOptions::at(*time)
        };
        let view = renderer.render(ctx, &s.model.view(), camera, &opts)?;
        let rgb = view.channel_u8(
            ndvg_core::render::Channel::Rgb,
            &ndvg_core::render::ChannelScale {
                near: 0.0,
                far: 1.0,
                motion_peak: None,
            },
        );
        let path = req.out.join(format!("rgb_{i:03}.png"));
        image::RgbImage::from_raw(view.width, view.height, rgb)
            .context("frame size")?
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(encode_video(&req.out, req.path.len()))
}

/// OUT/sweep.mp4 from the first `frames` of OUT/rgb_NNN.png (older frames past them, from a
/// longer sweep into the same folder, are left out), H.264 in yuv420p, padded to even sizes.
fn encode_video(dir: &Path, frames: usize) -> Result<PathBuf, String> {
    let frames = frames.to_string();
    let args = [
        "-y",
        "-loglevel",
        "error",
        "-framerate",
        "24",
        "-i",
        "rgb_%03d.png",
        "-frames:v",
        &frames,
        "-vf",
        "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        "-pix_fmt",
        "yuv420p",
        "sweep.mp4",
    ];
    match std::process::Command::new("ffmpeg")
        .args(args)
        .current_dir(dir)
        .output()
    {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err("no ffmpeg on the PATH for an MP4".into())
        }
        Err(e) => Err(format!("ffmpeg did not start: {e}")),
        Ok(out) if !out.status.success() => Err(format!(
            "ffmpeg failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )),
        Ok(_) => Ok(dir.join("sweep.mp4")),
    }
}
