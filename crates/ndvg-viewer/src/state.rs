//! What the viewer shows, apart from the window: the time and its playback, the camera
//! (free orbit or a dataset camera), the channel, and the render request they make. Kept
//! free of egui so tests drive it directly.

use glam::Vec3;
use ndvg_core::data::{Camera, SplitKind};
use ndvg_core::render::Channel;

use crate::orbit::{scaled, OrbitCamera};

/// A dataset camera the view is snapped to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Snapped {
    pub split: SplitKind,
    pub index: usize,
    pub camera: Camera,
    /// The frame's own time: its ground truth is shown when the view's time is this.
    pub time: f32,
}

/// One image to render.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderRequest {
    pub camera: Camera,
    pub time: f32,
    /// The canonical space: no deformation.
    pub canonical: bool,
    /// Scale of the preview rendered first (1: none).
    pub preview_scale: f32,
    /// The dataset frame whose ground truth the result is compared with.
    pub compare: Option<(SplitKind, usize)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ViewerState {
    pub time: f32,
    pub playing: bool,
    /// Time units per second while playing ([0, 1] takes 1 / speed seconds).
    pub speed: f32,
    /// Playing past 1 starts again at 0 (otherwise it stops there).
    pub looping: bool,
    pub channel: Channel,
    pub canonical: bool,
    pub orbit: OrbitCamera,
    /// While set, the view is this camera; moving the camera turns it into the orbit.
    pub snapped: Option<Snapped>,
    /// The training frames' times, sorted, without repeats.
    pub training_times: Vec<f32>,
    /// Full resolution of the free camera.
    pub size: (u32, u32),
    /// Preview scale while the view changes (the refined image follows when it is still).
    pub preview_scale: f32,
}

impl ViewerState {
    /// A view from `camera` (its resolution is the view's), orbiting the scene's origin.
    pub fn new(camera: &Camera, mut training_times: Vec<f32>) -> Self {
        training_times.retain(|t| t.is_finite());
        training_times.sort_by(f32::total_cmp);
        training_times.dedup();
        Self {
            time: 0.0,
            playing: false,
            speed: 0.2,
            looping: true,
            channel: Channel::Rgb,
            canonical: false,
            orbit: OrbitCamera::from_camera(camera, Vec3::ZERO),
            snapped: None,
            training_times,
            size: (camera.width, camera.height),
            preview_scale: 0.5,
        }
    }

    /// Moves time on by `dt` seconds of playback; returns whether it changed.
    pub fn advance(&mut self, dt: f32) -> bool {
        if !self.playing || dt <= 0.0 {
            return false;
        }
        let mut t = self.time + self.speed * dt;
        if t > 1.0 {
            if self.looping {
                t = t.rem_euclid(1.0);
            } else {
                t = 1.0;
                self.playing = false;
            }
        }
        self.time = t;
        true
    }

    pub fn set_time(&mut self, t: f32) {
        self.time = t.clamp(0.0, 1.0);
    }

    /// Jumps to the next (`forward`) or previous training time.
    pub fn step_training_time(&mut self, forward: bool) {
        let eps = 1e-6;
        let next = if forward {
            self.training_times.iter().find(|&&t| t > self.time + eps)
        } else {
            self.training_times
                .iter()
                .rev()
                .find(|&&t| t < self.time - eps)
        };
        if let Some(&t) = next {
            self.time = t;
        }
    }

    /// The training frame whose time is nearest: (its rank among the sorted times, its time).
    pub fn nearest_training_time(&self) -> Option<(usize, f32)> {
        self.training_times
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| (a.1 - self.time).abs().total_cmp(&(b.1 - self.time).abs()))
    }

    pub fn snap(&mut self, snapped: Snapped) {
        self.orbit = OrbitCamera::from_camera(&snapped.camera, self.orbit.target);
        self.time = snapped.time;
        self.snapped = Some(snapped);
    }

    /// The free camera from here on (called before any camera move).
    pub fn unsnap(&mut self) {
        if let Some(s) = self.snapped.take() {
            self.orbit = OrbitCamera::from_camera(&s.camera, self.orbit.target);
            self.size = (s.camera.width, s.camera.height);
        }
    }

    pub fn camera(&self) -> Camera {
        match &self.snapped {
            Some(s) => s.camera,
            None => self.orbit.camera(self.size.0, self.size.1),
        }
    }

    /// The image the view shows now; a preview first unless `refine_only`.
    pub fn request(&self, refine_only: bool) -> RenderRequest {
        let compare = self
            .snapped
            .filter(|s| (s.time - self.time).abs() < 1e-6 && !self.canonical)
            .map(|s| (s.split, s.index));
        RenderRequest {
            camera: self.camera(),
            time: self.time,
            canonical: self.canonical,
            preview_scale: if refine_only { 1.0 } else { self.preview_scale },
            compare,
        }
    }
}

/// What an exported sweep moves through.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SweepKind {
    /// The current camera, t from 0 to 1.
    Time,
    /// One turn around the orbit's target at the current time.
    Orbit,
    /// One turn around the target while t goes from 0 to 1.
    OrbitThroughTime,
}

impl SweepKind {
    pub const ALL: [SweepKind; 3] = [
        SweepKind::Time,
        SweepKind::Orbit,
        SweepKind::OrbitThroughTime,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SweepKind::Time => "time",
            SweepKind::Orbit => "orbit",
            SweepKind::OrbitThroughTime => "orbit through time",
        }
    }
}

impl ViewerState {
    /// The cameras and times of a sweep of `frames` frames from the current view. Time runs
    /// over [0, 1] with both ends included; an orbit turns once, its last frame one step
    /// short of the first (so the video loops).
    pub fn sweep_path(&self, kind: SweepKind, frames: u32) -> Vec<(Camera, f32)> {
        let n = frames.max(1);
        let time_at = |i: u32| {
            if n > 1 {
                i as f32 / (n - 1) as f32
            } else {
                0.0
            }
        };
        // The orbit through the shown camera, at its resolution.
        let (mut orbit, size) = match &self.snapped {
            Some(s) => (
                OrbitCamera::from_camera(&s.camera, self.orbit.target),
                (s.camera.width, s.camera.height),
            ),
            None => (self.orbit, self.size),
        };
        let yaw0 = orbit.yaw;
        (0..n)
            .map(|i| {
                let turn = std::f32::consts::TAU * i as f32 / n as f32;
                match kind {
                    SweepKind::Time => (self.camera(), time_at(i)),
                    SweepKind::Orbit | SweepKind::OrbitThroughTime => {
                        orbit.yaw = (yaw0 + turn).rem_euclid(std::f32::consts::TAU);
                        (
                            orbit.camera(size.0, size.1),
                            if kind == SweepKind::Orbit {
                                self.time
                            } else {
                                time_at(i)
                            },
                        )
                    }
                }
            })
            .collect()
    }
}

impl RenderRequest {
    /// Whether two requests show the same image (the preview scale aside).
    pub fn same_image(&self, other: &RenderRequest) -> bool {
        self.camera == other.camera && self.time == other.time && self.canonical == other.canonical
    }

    /// The preview's camera.
    pub fn preview_camera(&self) -> Camera {
        scaled(&self.camera, self.preview_scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sweeps_cover_time_or_one_turn_from_the_shown_view() {
        let mut s = state();
        s.set_time(0.3);
        let time = s.sweep_path(SweepKind::Time, 5);
        assert!(time.iter().all(|(c, _)| *c == s.camera()));
        assert_eq!(
            time.iter().map(|(_, t)| *t).collect::<Vec<_>>(),
            vec![0.0, 0.25, 0.5, 0.75, 1.0]
        );
        let orbit = s.sweep_path(SweepKind::Orbit, 8);
        assert!(
            orbit[0].0.origin.distance(s.camera().origin) < 1e-5,
            "the turn starts at the shown camera"
        );
        assert!(orbit.iter().all(|(_, t)| *t == 0.3));
        let d0 = (orbit[0].0.origin - s.orbit.target).length();
        for (c, _) in &orbit {
            assert!(
                ((c.origin - s.orbit.target).length() - d0).abs() < 1e-4,
                "the distance stays"
            );
        }
        // Frame 4 of 8 is half a turn: opposite the first across the target's vertical axis.
        let (a, b) = (
            orbit[0].0.origin - s.orbit.target,
            orbit[4].0.origin - s.orbit.target,
        );
        assert!((a.x + b.x).abs() < 1e-4 && (a.y + b.y).abs() < 1e-4 && (a.z - b.z).abs() < 1e-4);
        let both = s.sweep_path(SweepKind::OrbitThroughTime, 5);
        assert_eq!((both[0].1, both[4].1), (0.0, 1.0));
    }

    fn state() -> ViewerState {
        let c = Camera::look_at(Vec3::new(0.0, -4.0, 1.0), Vec3::ZERO, Vec3::Z, 40, 30, 50.0);
        ViewerState::new(&c, vec![0.5, 0.0, 1.0, 0.25, 0.5, f32::NAN])
    }

    #[test]
    fn playback_advances_loops_and_stops() {
        let mut s = state();
        assert!(!s.advance(0.1), "paused: time stays");
        s.playing = true;
        s.speed = 0.5;
        assert!(s.advance(1.0));
        assert!((s.time - 0.5).abs() < 1e-6);
        s.advance(1.2);
        assert!((s.time - 0.1).abs() < 1e-5, "looped to {}", s.time);
        s.looping = false;
        s.advance(10.0);
        assert_eq!(s.time, 1.0);
        assert!(!s.playing, "stops at the end without looping");
    }

    #[test]
    fn training_times_step_and_name_the_nearest() {
        let mut s = state();
        assert_eq!(s.training_times, vec![0.0, 0.25, 0.5, 1.0]);
        s.set_time(0.3);
        assert_eq!(s.nearest_training_time(), Some((1, 0.25)));
        s.step_training_time(true);
        assert_eq!(s.time, 0.5);
        s.step_training_time(false);
        s.step_training_time(false);
        assert_eq!(s.time, 0.0);
        s.step_training_time(false);
        assert_eq!(s.time, 0.0, "nothing before the first");
    }

    #[test]
    fn a_snapped_camera_compares_with_its_frame_until_moved() {
        let mut s = state();
        let cam = Camera::look_at(Vec3::new(3.0, 3.0, 2.0), Vec3::ZERO, Vec3::Z, 20, 20, 30.0);
        s.snap(Snapped {
            split: SplitKind::Test,
            index: 2,
            camera: cam,
            time: 0.25,
        });
        let r = s.request(false);
        assert_eq!(r.camera, cam);
        assert_eq!(r.compare, Some((SplitKind::Test, 2)));
        s.set_time(0.5);
        assert_eq!(
            s.request(false).compare,
            None,
            "another time has no ground truth"
        );
        s.unsnap();
        s.orbit.orbit(0.1, 0.0);
        let moved = s.request(false);
        assert_ne!(moved.camera, cam);
        assert_eq!((moved.camera.width, moved.camera.height), (20, 20));
        assert_eq!(moved.preview_camera().width, 10);
    }
}
