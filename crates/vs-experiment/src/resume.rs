//! The checkpoints of a run directory, from which `fqi --resume DIR` continues an interrupted
//! run ([`crate::pipeline::resume`]). A resumed run's results are bitwise those of an
//! uninterrupted run (wall-clock seconds aside).
//!
//! `DIR/checkpoints/` holds, each file written atomically (temporary + rename):
//!
//! | file | written | holds |
//! | --- | --- | --- |
//! | `run.json` | at the start | the config as asked for, the cache, the extractor's kind and fingerprint |
//! | `train.safetensors` | every `train_checkpoint_every` Adam iterations | weights, Adam moments, batch stream, loss history ([`vs_dynamics::TrainCheckpoint`]) |
//! | `train-report.json` | when training ends (before the model enters the cache) | the training report |
//! | `learn-<method>.json` | after each FQI sampling iteration / CEM iteration | [`vs_fqi::fqi::FqiCheckpoint`], [`vs_fqi::cem::CemCheckpoint`] |
//! | `method-<method>.json` | when a method's evaluation ends | its [`crate::pipeline::MethodResult`] |
//!
//! The directory is locked (`DIR/.fqi.lock`, flock) while a process works in it, so two
//! processes never write one run. When the run completes, `checkpoints/` is removed.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::cache::FileLock;
use crate::config::RunConfig;

/// The checkpoint directory's name inside a run directory.
pub const CHECKPOINTS: &str = "checkpoints";
/// What a run's start records, in `checkpoints/run.json`.
pub const RUN_STATE: &str = "run.json";
const LOCK: &str = ".fqi.lock";

/// Everything `--resume` needs besides the checkpoints themselves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// The config as given to the run (features as asked for, e.g. `onnx:FILE`, before the
    /// extractor's kind replaced them in `config.toml`).
    pub requested: RunConfig,
    /// The artifact cache the run used.
    pub cache: PathBuf,
    /// The extractor's kind and weights fingerprint: a resume must open the same one.
    pub kind: String,
    pub fingerprint: String,
}

/// A run directory held by this process.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    /// Whether this run created `root` (a failed run without progress removes it again).
    created: bool,
    lock: Option<FileLock>,
}

impl RunDir {
    fn lock(root: &Path) -> Result<FileLock> {
        FileLock::try_acquire(&root.join(LOCK))?.ok_or_else(|| {
            anyhow::anyhow!(
                "run directory {} is in use by another fqi process",
                root.display()
            )
        })
    }

    /// Start a fresh run in `root` (created if missing): old checkpoints are removed and
    /// `state` recorded.
    pub fn start(root: &Path, state: &RunState) -> Result<Self> {
        let created = !root.exists();
        std::fs::create_dir_all(root)
            .with_context(|| format!("creating run directory {}", root.display()))?;
        let lock = match Self::lock(root) {
            Ok(l) => l,
            Err(e) => {
                if created {
                    let _ = std::fs::remove_dir_all(root);
                }
                return Err(e);
            }
        };
        let dir = Self {
            root: root.to_path_buf(),
            created,
            lock: Some(lock),
        };
        let ck = dir.checkpoints();
        if ck.exists() {
            std::fs::remove_dir_all(&ck)
                .with_context(|| format!("removing old checkpoints {}", ck.display()))?;
        }
        std::fs::create_dir_all(&ck).with_context(|| format!("creating {}", ck.display()))?;
        dir.save_json(RUN_STATE, state)?;
        Ok(dir)
    }

    /// Reopen the interrupted run in `root` and read what its start recorded.
    pub fn reopen(root: &Path) -> Result<(Self, RunState)> {
        let state_path = root.join(CHECKPOINTS).join(RUN_STATE);
        if !state_path.exists() {
            if root.join("results.json").exists() {
                bail!(
                    "{} holds a finished run (results.json, no checkpoints): nothing to resume",
                    root.display()
                );
            }
            bail!(
                "{} holds no run to resume (no {})",
                root.display(),
                state_path.display()
            );
        }
        let lock = Self::lock(root)?;
        let dir = Self {
            root: root.to_path_buf(),
            created: false,
            lock: Some(lock),
        };
        let state = dir
            .load_json::<RunState>(RUN_STATE)?
            .with_context(|| format!("reading {}", state_path.display()))?;
        Ok((dir, state))
    }

    /// The run directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `root/checkpoints`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join(CHECKPOINTS)
    }

    /// A checkpoint file's path.
    pub fn path(&self, name: &str) -> PathBuf {
        self.checkpoints().join(name)
    }

    /// Write `value` as JSON to checkpoint `name`, atomically.
    pub fn save_json<T: Serialize + ?Sized>(&self, name: &str, value: &T) -> Result<()> {
        let p = self.path(name);
        let json =
            serde_json::to_vec(value).with_context(|| format!("encoding {}", p.display()))?;
        vs_dynamics::write_atomic(&p, &json).with_context(|| format!("writing {}", p.display()))
    }

    /// Checkpoint `name`, if it exists.
    pub fn load_json<T: DeserializeOwned>(&self, name: &str) -> Result<Option<T>> {
        let p = self.path(name);
        let bytes = match std::fs::read(&p) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
        };
        serde_json::from_slice(&bytes)
            .map(Some)
            .with_context(|| format!("{}: not a checkpoint this build reads", p.display()))
    }

    /// Checkpoint `name`, or None (with one line on stderr) when it is unreadable: the step it
    /// belongs to then starts over, which costs time but never changes results.
    pub fn load_json_or_restart<T: DeserializeOwned>(&self, name: &str) -> Option<T> {
        match self.load_json(name) {
            Ok(v) => v,
            Err(e) => {
                eprintln!(
                    "resume: ignoring {} ({}); that step starts over",
                    self.path(name).display(),
                    format!("{e:#}").replace('\n', " ")
                );
                None
            }
        }
    }

    /// Whether anything beyond the start record was checkpointed.
    pub fn made_progress(&self) -> bool {
        std::fs::read_dir(self.checkpoints())
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .any(|n| n != RUN_STATE && !n.starts_with('.'))
            })
            .unwrap_or(false)
    }

    /// The run completed: remove its checkpoints and release the directory.
    pub fn finish(mut self) -> Result<()> {
        let ck = self.checkpoints();
        std::fs::remove_dir_all(&ck).with_context(|| format!("removing {}", ck.display()))?;
        self.release();
        Ok(())
    }

    /// The run failed with `e`. Without progress the directory goes (the whole directory if
    /// this run created it, else what this run wrote in it), so a failed start leaves nothing
    /// behind; with progress it stays for `fqi --resume`, and the error says so.
    pub fn fail(mut self, e: anyhow::Error) -> anyhow::Error {
        if self.made_progress() {
            let root = self.root.display().to_string();
            self.release();
            return e.context(format!(
                "the run stopped; {root} keeps its checkpoints: `fqi --resume {root}` continues it"
            ));
        }
        if self.created {
            let _ = std::fs::remove_dir_all(&self.root);
        } else {
            let _ = std::fs::remove_dir_all(self.checkpoints());
            let _ = std::fs::remove_file(self.root.join("config.toml"));
        }
        self.release();
        e
    }

    fn release(&mut self) {
        if let Some(l) = self.lock.take() {
            // Unlinked while held: a process that opened it before sees the dead inode and
            // gets the lock; that is fine, this run is over.
            let _ = std::fs::remove_file(l.path());
        }
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        self.release();
    }
}
