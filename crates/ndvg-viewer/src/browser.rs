//! A file browser inside the window, so opening needs no system dialog (and no portal or GTK
//! on Linux): walk folders, open a checkpoint, or follow a run folder.

use std::path::{Path, PathBuf};

use eframe::egui;

/// One row of a listed folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Entry {
    pub path: PathBuf,
    pub name: String,
    pub kind: EntryKind,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EntryKind {
    /// A folder; `run` when it holds checkpoints (a training run to open or follow).
    Folder {
        run: bool,
    },
    Checkpoint,
}

/// Whether `path` names a checkpoint file.
pub fn is_checkpoint(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "safetensors")
}

/// Folders first, then checkpoints, each by name; hidden entries and other files left out.
pub fn list(dir: &Path) -> std::io::Result<Vec<Entry>> {
    let mut entries = Vec::new();
    for item in std::fs::read_dir(dir)? {
        let item = item?;
        let name = item.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let path = item.path();
        let kind = if path.is_dir() {
            // An unreadable folder is still listed; entering it reports why it cannot be read.
            let run = std::fs::read_dir(&path)
                .map(|r| r.flatten().any(|e| is_checkpoint(&e.path())))
                .unwrap_or(false);
            EntryKind::Folder { run }
        } else if is_checkpoint(&path) {
            EntryKind::Checkpoint
        } else {
            continue;
        };
        entries.push(Entry { path, name, kind });
    }
    entries.sort_by(|a, b| {
        matches!(b.kind, EntryKind::Folder { .. })
            .cmp(&matches!(a.kind, EntryKind::Folder { .. }))
            .then_with(|| a.name.cmp(&b.name))
    });
    Ok(entries)
}

pub struct FileBrowser {
    pub dir: PathBuf,
    entries: Vec<Entry>,
    error: Option<String>,
}

impl FileBrowser {
    /// Starts in `start`'s folder (its parent when it is a file), else the working folder.
    pub fn new(start: &Path) -> Self {
        let dir = if start.is_dir() {
            start.to_path_buf()
        } else {
            start
                .parent()
                .filter(|p| p.is_dir())
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from("."))
        };
        let dir = dir.canonicalize().unwrap_or(dir);
        let mut b = Self {
            dir: dir.clone(),
            entries: Vec::new(),
            error: None,
        };
        b.enter(dir);
        b
    }

    pub fn enter(&mut self, dir: PathBuf) {
        match list(&dir) {
            Ok(entries) => {
                self.entries = entries;
                self.dir = dir;
                self.error = None;
            }
            Err(e) => self.error = Some(format!("{}: {e}", dir.display())),
        }
    }

    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// Draws the browser as a window; returns the path chosen this frame. `open` becomes
    /// false when the window is closed.
    pub fn show(&mut self, ctx: &egui::Context, open: &mut bool) -> Option<PathBuf> {
        let mut chosen = None;
        let mut enter = None;
        egui::Window::new("Open a checkpoint or run folder")
            .open(open)
            .default_size([420.0, 360.0])
            .show(ctx, |ui| {
                ui.horizontal(|ui| {
                    if ui.button("up").clicked() {
                        enter = self.dir.parent().map(Path::to_path_buf);
                    }
                    ui.label(self.dir.display().to_string());
                });
                if let Some(e) = &self.error {
                    ui.colored_label(egui::Color32::from_rgb(220, 80, 60), e);
                }
                ui.separator();
                egui::ScrollArea::vertical().show(ui, |ui| {
                    if self.entries.is_empty() {
                        ui.weak("no folders or checkpoints here");
                    }
                    for e in &self.entries {
                        ui.horizontal(|ui| match e.kind {
                            EntryKind::Folder { run } => {
                                if ui
                                    .selectable_label(false, format!("[{}]", e.name))
                                    .clicked()
                                {
                                    enter = Some(e.path.clone());
                                }
                                if run
                                    && ui
                                        .small_button("open run")
                                        .on_hover_text(
                                            "open its newest checkpoint and follow the run",
                                        )
                                        .clicked()
                                {
                                    chosen = Some(e.path.clone());
                                }
                            }
                            EntryKind::Checkpoint => {
                                if ui.selectable_label(false, &e.name).clicked() {
                                    chosen = Some(e.path.clone());
                                }
                            }
                        });
                    }
                });
            });
        if let Some(dir) = enter {
            self.enter(dir);
        }
        chosen
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_folders_then_checkpoints_and_marks_runs() {
        let root = std::env::temp_dir().join(format!("ndvg-browser-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        for d in ["b_run", "a_plain", ".hidden"] {
            std::fs::create_dir_all(root.join(d)).unwrap();
        }
        for f in [
            "b_run/fine.safetensors",
            "z.safetensors",
            "notes.txt",
            "c.safetensors",
        ] {
            std::fs::write(root.join(f), b"x").unwrap();
        }
        let names: Vec<(String, EntryKind)> = list(&root)
            .unwrap()
            .into_iter()
            .map(|e| (e.name, e.kind))
            .collect();
        assert_eq!(
            names,
            vec![
                ("a_plain".into(), EntryKind::Folder { run: false }),
                ("b_run".into(), EntryKind::Folder { run: true }),
                ("c.safetensors".into(), EntryKind::Checkpoint),
                ("z.safetensors".into(), EntryKind::Checkpoint),
            ]
        );
        // A file as the start opens its folder; a folder that cannot be listed says why.
        let mut b = FileBrowser::new(&root.join("c.safetensors"));
        assert_eq!(b.dir, root.canonicalize().unwrap());
        b.enter(root.join("missing"));
        assert!(b.error.as_deref().is_some_and(|e| e.contains("missing")));
        assert_eq!(b.entries().len(), 4, "the listing stays");
        std::fs::remove_dir_all(&root).ok();
    }
}
