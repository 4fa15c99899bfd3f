//! What a run says and is told: the [`TrainEvent`]s it reports to its consumer (the
//! command line, the viewer, the tests), the [`Control`] that pauses and stops it, the
//! [`RunOptions`] it starts with and the [`Outcome`] it ends with.

use super::*;

/// The two stages of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StageKind {
    Coarse,
    Fine,
}

impl StageKind {
    pub fn name(self) -> &'static str {
        match self {
            StageKind::Coarse => "coarse",
            StageKind::Fine => "fine",
        }
    }

    /// The file a finished stage is saved to.
    pub fn file(self) -> &'static str {
        match self {
            StageKind::Coarse => "coarse.safetensors",
            StageKind::Fine => "fine.safetensors",
        }
    }

    pub(super) fn parse(name: &str) -> Option<Self> {
        match name {
            "coarse" => Some(StageKind::Coarse),
            "fine" => Some(StageKind::Fine),
            _ => None,
        }
    }
}

impl std::fmt::Display for StageKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Times a stage lowers its learning rates, after steps the optimiser's guard refused or
/// after going back to its last good state on a non-finite loss, before it stops.
pub const MAX_GUARD_INCIDENTS: u32 = 3;

/// The rolling checkpoint of a run folder: its newest state, for resuming.
pub const LATEST_CHECKPOINT: &str = "checkpoint.safetensors";

/// What happened, in the order it happened.
#[derive(Clone, Debug)]
pub enum TrainEvent {
    Started {
        scene: String,
        width: u32,
        height: u32,
        images: usize,
        preset: String,
        adapter: String,
        resumed: Option<(StageKind, u32)>,
    },
    StageStarted {
        stage: StageKind,
        first: u32,
        iters: u32,
    },
    /// A logged step: its losses and the stage's rates.
    Step {
        stage: StageKind,
        stats: StepStats,
        iters: u32,
        wall_s: f64,
        rays_per_s: f64,
        eta_s: f64,
    },
    /// What the host asked of the device during one step after warm-up that does not log
    /// (with `RunOptions::profile`): buffers and bind groups created, submits, blocking
    /// waits, dispatches.
    StepCounts {
        stage: StageKind,
        iteration: u32,
        counts: HostCounts,
    },
    /// The mean PSNR of the fixed subset of test views at a step (`RunOptions::test_every`):
    /// the points of a PSNR-against-wall-time curve.
    TestViews {
        stage: StageKind,
        iteration: u32,
        /// Training seconds so far (these evaluations left out).
        wall_s: f64,
        psnr: f64,
        views: usize,
    },
    /// GPU time of every dispatch of one profiled step (with `RunOptions::profile`).
    Profiled {
        stage: StageKind,
        iteration: u32,
        timings: Vec<KernelTiming>,
    },
    /// An effect left on `auto` until the coarse model could measure it (view-dependent
    /// colour), now decided: its decision line, the resolved effects (what the fine stage's
    /// checkpoints record, and what a consumer writes back to the run's configuration), and
    /// the seconds the measure took.
    EffectDecided {
        line: String,
        effects: EffectSettings,
        seconds: f64,
    },
    /// The fine stage's box and masks, derived from the coarse model.
    FinePrepared {
        bounds: Aabb,
        coarse_bounds: Aabb,
        deform_mask_occupied: f64,
        canonical_mask_occupied: f64,
        seconds: f64,
    },
    CheckpointWritten {
        path: PathBuf,
        stage: StageKind,
        iteration: u32,
    },
    Paused {
        stage: StageKind,
        iteration: u32,
    },
    Resumed {
        stage: StageKind,
        iteration: u32,
    },
    Warning(String),
    /// What the run was estimated to need of the device before it started (and was checked
    /// against the device's memory).
    DeviceEstimated {
        needs: crate::train::stage::DeviceNeeds,
    },
    /// A copy of the model being trained, made on the GPU every
    /// [`RunOptions::snapshot_every`] steps and at the end of each stage: a viewer renders
    /// it on its own thread while training goes on.
    Snapshot {
        stage: StageKind,
        iteration: u32,
        model: Arc<TrainedModel>,
    },
    /// The render-time occupancy masks of the final model, built for its evaluation.
    TimeMasksBuilt {
        buckets: u32,
        /// Occupied share of each bucket's vertices.
        occupied: Vec<f64>,
        seconds: f64,
    },
    /// Both stages are done and saved.
    Trained {
        wall_s: f64,
        checkpoint: PathBuf,
    },
    /// One scored view: `image` is where its render belongs (`out/eval/<split>/r_NNN.png`),
    /// `truth` the dataset's image it was scored against.
    EvalView {
        split: SplitKind,
        index: usize,
        total: usize,
        view: Arc<RenderedView>,
        time: f32,
        image: PathBuf,
        truth: PathBuf,
        psnr: f64,
        ssim: f64,
        silhouette_iou: Option<f64>,
        render_s: f64,
    },
    Evaluated {
        split: SplitKind,
        metrics: SplitMetrics,
    },
}

/// Pause and stop requests, shared with whoever drives the run (Ctrl-C, a viewer, a test).
#[derive(Debug, Default)]
pub struct Control {
    stop: AtomicBool,
    pause: AtomicBool,
}

impl Control {
    /// Asks the run to save its state and return at the next step.
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    pub fn set_paused(&self, paused: bool) {
        self.pause.store(paused, Ordering::SeqCst);
    }

    pub fn paused(&self) -> bool {
        self.pause.load(Ordering::SeqCst)
    }
}

/// How a run is set up besides its configuration.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Where checkpoints are written.
    pub out: PathBuf,
    /// The scene folder, recorded in checkpoints (so eval and render find it).
    pub data: PathBuf,
    /// Split rendered and scored after training.
    pub eval_split: Option<SplitKind>,
    /// Score only the first N views of the split.
    pub eval_limit: Option<usize>,
    /// Time every kernel of one step per stage (step 10, or the stage's last).
    pub profile: bool,
    /// Continue from this checkpoint (of this run's configuration).
    pub resume: Option<Checkpoint>,
    /// Emit a [`TrainEvent::Snapshot`] every this many steps (0: never).
    pub snapshot_every: u32,
    /// The evaluation after training renders with these render-time occupancy masks
    /// ([`TimeMasks`]); `None` renders every sample the training masks keep.
    pub time_masks: Option<TimeMaskSettings>,
    /// Every this many steps of each stage (and at its end), score a fixed subset of the
    /// test views ([`TrainEvent::TestViews`]; 0: never). Their time is left out of the
    /// run's wall time.
    pub test_every: u32,
    /// Test views in that subset (evenly spread over the split).
    pub test_views: usize,
}

/// How a run ended.
#[derive(Clone, Debug)]
pub enum Outcome {
    Finished {
        checkpoint: PathBuf,
        metrics: Option<SplitMetrics>,
    },
    /// Stopped on request; the state is in `checkpoint` (resume from it).
    Stopped { checkpoint: PathBuf },
}
