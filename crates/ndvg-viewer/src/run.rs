//! Following a training run from its folder: the newest checkpoint as it is written, and the
//! curves of `log.jsonl` so far. Checkpoints are written atomically (temporary file, then
//! rename), so a file that appears is whole.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// The files a run writes its state to (`ndvg-train train`).
const CHECKPOINT_FILES: [&str; 3] = [
    "checkpoint.safetensors",
    "coarse.safetensors",
    "fine.safetensors",
];
/// How often the folder is looked at.
const POLL_EVERY: Duration = Duration::from_secs(2);

/// One row of `log.jsonl` that the curves use.
#[derive(Clone, Debug, PartialEq)]
pub struct LogPoint {
    pub stage: String,
    pub iteration: u32,
    pub wall_s: f64,
    /// The photometric loss of the step.
    pub photo: f64,
    /// PSNR of the step's batch.
    pub psnr: f64,
    /// Mean PSNR of the run's fixed test views, on rows that score them (`--test-every`).
    pub test_psnr: Option<f64>,
}

pub struct RunFollower {
    pub dir: PathBuf,
    /// The checkpoint last handed out, and when it was written.
    last: Option<(PathBuf, SystemTime)>,
    last_poll: Option<Instant>,
    pub points: Vec<LogPoint>,
    /// Bytes of log.jsonl already read.
    log_read: u64,
    /// The run's final test PSNR, once metrics.json is written.
    pub test_psnr: Option<f64>,
}

impl RunFollower {
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            last: None,
            last_poll: None,
            points: Vec::new(),
            log_read: 0,
            test_psnr: None,
        }
    }

    /// The most recently written checkpoint of the folder, where it is newer than the last
    /// one returned; reads the log's new rows too. Looks at most every two seconds unless
    /// `now` is set.
    pub fn poll(&mut self, now: bool) -> Option<PathBuf> {
        if !now && self.last_poll.is_some_and(|t| t.elapsed() < POLL_EVERY) {
            return None;
        }
        self.last_poll = Some(Instant::now());
        self.read_log();
        if self.test_psnr.is_none() {
            self.test_psnr = std::fs::read(self.dir.join("metrics.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                .and_then(|m| m["mean_psnr"].as_f64());
        }
        let newest = CHECKPOINT_FILES
            .iter()
            .map(|f| self.dir.join(f))
            .filter_map(|p| {
                std::fs::metadata(&p)
                    .and_then(|m| m.modified())
                    .ok()
                    .map(|t| (p, t))
            })
            .max_by_key(|(_, t)| *t)?;
        if self
            .last
            .as_ref()
            .is_some_and(|(p, t)| *p == newest.0 && *t >= newest.1)
        {
            return None;
        }
        self.last = Some(newest.clone());
        Some(newest.0)
    }

    fn read_log(&mut self) {
        use std::io::{Read, Seek, SeekFrom};
        let Ok(mut f) = std::fs::File::open(self.dir.join("log.jsonl")) else {
            return;
        };
        if f.seek(SeekFrom::Start(self.log_read)).is_err() {
            return;
        }
        let mut text = String::new();
        if f.read_to_string(&mut text).is_err() {
            return;
        }
        // Only whole lines: a row being written is read on the next poll.
        let whole = text.rfind('\n').map_or(0, |i| i + 1);
        for line in text[..whole].lines() {
            if let Some(p) = parse_row(line) {
                self.points.push(p);
            }
        }
        self.log_read += whole as u64;
    }

    /// (x, y) series over one axis for both stages: x counts coarse iterations first, then
    /// the fine ones after them.
    pub fn series(&self, value: impl Fn(&LogPoint) -> f64) -> Vec<(f64, f64)> {
        let coarse_end = self
            .points
            .iter()
            .filter(|p| p.stage == "coarse")
            .map(|p| p.iteration)
            .max()
            .unwrap_or(0);
        self.points
            .iter()
            .map(|p| {
                (
                    if p.stage == "fine" {
                        coarse_end + p.iteration
                    } else {
                        p.iteration
                    } as f64,
                    value(p),
                )
            })
            .collect()
    }
}

fn parse_row(line: &str) -> Option<LogPoint> {
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    Some(LogPoint {
        stage: v["stage"].as_str()?.to_string(),
        iteration: v["iteration"].as_u64()? as u32,
        wall_s: v["wall_s"].as_f64().unwrap_or(f64::NAN),
        photo: v["loss"]["photo"].as_f64().unwrap_or(f64::NAN),
        psnr: v["psnr"].as_f64().unwrap_or(f64::NAN),
        test_psnr: v["test_psnr"].as_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_folder_hands_out_each_new_checkpoint_once_and_grows_its_curves() {
        let dir = std::env::temp_dir().join(format!("ndvg-follow-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut f = RunFollower::new(&dir);
        assert_eq!(f.poll(true), None, "nothing written yet");
        let row = |stage: &str, it: u32, psnr: f64| {
            format!("{{\"stage\":\"{stage}\",\"iteration\":{it},\"wall_s\":1.5,\"loss\":{{\"photo\":0.02}},\"psnr\":{psnr}}}\n")
        };
        std::fs::write(
            dir.join("log.jsonl"),
            row("coarse", 20, 14.0) + &row("coarse", 40, 15.0) + "{\"stage\":\"fi",
        )
        .unwrap();
        std::fs::write(dir.join("checkpoint.safetensors"), b"a").unwrap();
        assert_eq!(f.poll(true), Some(dir.join("checkpoint.safetensors")));
        assert_eq!(f.poll(true), None, "the same file is not handed out twice");
        assert_eq!(f.points.len(), 2, "the half-written row waits");
        // The rest of that row, and a newer stage file.
        let mut log = std::fs::read_to_string(dir.join("log.jsonl")).unwrap();
        log.truncate(log.rfind('\n').unwrap() + 1);
        std::fs::write(dir.join("log.jsonl"), log + &row("fine", 20, 20.0)).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        std::fs::write(dir.join("coarse.safetensors"), b"b").unwrap();
        assert_eq!(f.poll(true), Some(dir.join("coarse.safetensors")));
        assert_eq!(
            f.series(|p| p.psnr),
            vec![(20.0, 14.0), (40.0, 15.0), (60.0, 20.0)],
            "fine iterations follow the coarse ones"
        );
        std::fs::write(dir.join("metrics.json"), b"{\"mean_psnr\": 25.5}").unwrap();
        f.poll(true);
        assert_eq!(f.test_psnr, Some(25.5));
        std::fs::remove_dir_all(&dir).ok();
    }
}
