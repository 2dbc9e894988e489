//! The torch feature sidecar: `python -m vservo.features.serve` in a child process, spoken to
//! over its stdin/stdout (protocol in `python/vservo/features/serve.py`).
//!
//! Why a process and not an embedded interpreter: the `fqi` binary then links no libpython
//! (it builds and runs pixel features on machines without Python), and torch's threads and
//! memory stay out of the Rust process. A step sends every frame of the step in one request,
//! so the per-call overhead (~0.1 ms plus copying) is paid once per step, not per frame.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};

use serde::Deserialize;
use vs_dynamics::error::{DynamicsError, Result as DynResult};
use vs_dynamics::extractor::{reshape, FeatureExtractor, Frames};
use vs_dynamics::features::FeatureMaps;

use crate::FeatureError;

const REQ: &[u8; 4] = b"VSRQ";
const RESP: &[u8; 4] = b"VSRS";
/// Lines of the sidecar's stderr kept for error messages.
const STDERR_LINES: usize = 40;

/// How to start the sidecar.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SidecarOptions {
    /// The Python interpreter; default: `$VSERVO_PYTHON`, else `.venv/bin/python` in the
    /// current directory or one above it, else `python3`.
    pub python: Option<PathBuf>,
    /// torch's intra-op threads (default: torch's own choice).
    pub threads: Option<usize>,
}

impl SidecarOptions {
    /// The interpreter these options resolve to.
    pub fn resolve_python(&self) -> PathBuf {
        if let Some(p) = &self.python {
            return p.clone();
        }
        if let Some(p) = std::env::var_os("VSERVO_PYTHON").filter(|p| !p.is_empty()) {
            return PathBuf::from(p);
        }
        if let Ok(cwd) = std::env::current_dir() {
            for dir in cwd.ancestors() {
                let p = dir.join(".venv/bin/python");
                if p.is_file() {
                    return p;
                }
            }
        }
        PathBuf::from("python3")
    }
}

#[derive(Deserialize)]
struct Hello {
    ok: bool,
    #[serde(default)]
    error: String,
    #[serde(default)]
    kind: String,
    #[serde(default)]
    channels: usize,
    #[serde(default)]
    height: usize,
    #[serde(default)]
    width: usize,
    #[serde(default)]
    fingerprint: String,
    #[serde(default)]
    versions: serde_json::Value,
}

/// A torch extractor of `vservo.features` running in a sidecar process.
pub struct TorchSidecar {
    spec: String,
    python: String,
    kind: String,
    channels: usize,
    map: (usize, usize),
    fingerprint: String,
    versions: serde_json::Value,
    child: Child,
    stdin: BufWriter<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    /// Scratch for the little-endian f32 payload.
    bytes: Vec<u8>,
}

fn hint() -> String {
    "Install the Python side with `bash scripts/setup-python.sh` (creates .venv with vservo \
     and torch), or `pip install 'vservo[torch]'` into a Python of your choice and set \
     VSERVO_PYTHON to it"
        .to_string()
}

impl TorchSidecar {
    /// Start `python -m vservo.features.serve --spec <spec>` and read its handshake.
    pub fn start(
        spec: &str,
        weights: Option<&Path>,
        options: &SidecarOptions,
    ) -> Result<Self, FeatureError> {
        let python = options.resolve_python();
        let py = python.display().to_string();
        let mut cmd = Command::new(&python);
        cmd.args(["-m", "vservo.features.serve", "--spec", spec]);
        if let Some(w) = weights {
            cmd.arg("--weights").arg(w);
        }
        if let Some(t) = options.threads {
            cmd.arg("--threads").arg(t.to_string());
        }
        cmd.stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|source| FeatureError::NoPython {
            python: py.clone(),
            spec: spec.to_string(),
            hint: hint(),
            source,
        })?;
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        if let Some(err) = child.stderr.take() {
            let sink = Arc::clone(&stderr);
            std::thread::spawn(move || {
                for line in BufReader::new(err).lines().map_while(|l| l.ok()) {
                    if let Ok(mut q) = sink.lock() {
                        if q.len() == STDERR_LINES {
                            q.pop_front();
                        }
                        q.push_back(line);
                    }
                }
            });
        }
        let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
            return Err(FeatureError::Startup {
                python: py,
                spec: spec.into(),
                message: "no pipes to the child process".into(),
            });
        };
        let mut stdout = BufReader::new(stdout);
        let mut line = String::new();
        let read = stdout.read_line(&mut line);
        let fail = |child: &mut Child, message: String| {
            let _ = child.kill();
            let _ = child.wait();
            FeatureError::Startup {
                python: py.clone(),
                spec: spec.into(),
                message,
            }
        };
        if read.is_err() || line.trim().is_empty() {
            let _ = child.wait();
            std::thread::sleep(std::time::Duration::from_millis(50));
            let tail = stderr_tail(&stderr);
            let message = if tail.contains("No module named 'vservo'")
                || tail.contains("No module named vservo")
            {
                format!(
                    "the Python package vservo is not installed there. {}",
                    hint()
                )
            } else {
                format!(
                    "it exited without a handshake. Its stderr:\n{tail}\n{}",
                    hint()
                )
            };
            return Err(fail(&mut child, message));
        }
        let hello: Hello = match serde_json::from_str(line.trim()) {
            Ok(h) => h,
            Err(e) => {
                return Err(fail(
                    &mut child,
                    format!("unreadable handshake {:?}: {e}", line.trim()),
                ))
            }
        };
        if !hello.ok {
            return Err(fail(&mut child, hello.error));
        }
        if hello.channels == 0 || hello.height == 0 || hello.width == 0 {
            return Err(fail(
                &mut child,
                format!(
                    "handshake announces empty maps ({} x {} x {})",
                    hello.channels, hello.height, hello.width
                ),
            ));
        }
        Ok(Self {
            spec: spec.to_string(),
            python: py,
            kind: hello.kind,
            channels: hello.channels,
            map: (hello.height, hello.width),
            fingerprint: hello.fingerprint,
            versions: hello.versions,
            child,
            stdin: BufWriter::with_capacity(1 << 20, stdin),
            stdout,
            stderr,
            bytes: Vec::new(),
        })
    }

    /// Versions the sidecar reported (torch, vservo, threads).
    pub fn versions(&self) -> &serde_json::Value {
        &self.versions
    }

    /// The interpreter running the sidecar.
    pub fn python(&self) -> &str {
        &self.python
    }

    fn protocol(&self, message: impl Into<String>) -> DynamicsError {
        let mut message = message.into();
        let tail = stderr_tail(&self.stderr);
        if !tail.is_empty() {
            message = format!("{message}; sidecar stderr:\n{tail}");
        }
        DynamicsError::Invalid {
            what: format!("{} feature sidecar", self.spec),
            why: message,
        }
    }

    fn read_u32s<const N: usize>(&mut self) -> DynResult<[u32; N]> {
        let mut b = vec![0u8; 4 * N];
        self.stdout
            .read_exact(&mut b)
            .map_err(|e| self.protocol(format!("reading the response: {e} (did it crash?)")))?;
        Ok(std::array::from_fn(|i| {
            u32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
        }))
    }
}

fn stderr_tail(q: &Arc<Mutex<VecDeque<String>>>) -> String {
    q.lock()
        .map(|q| q.iter().cloned().collect::<Vec<_>>().join("\n"))
        .unwrap_or_default()
}

fn u32_of(v: usize, what: &str) -> DynResult<u32> {
    u32::try_from(v).map_err(|_| DynamicsError::Invalid {
        what: what.into(),
        why: format!("{v} does not fit the sidecar protocol (u32)"),
    })
}

impl FeatureExtractor for TorchSidecar {
    fn kind(&self) -> &str {
        &self.kind
    }

    fn channels(&self) -> usize {
        self.channels
    }

    /// A digest of the weights file the sidecar loaded.
    fn fingerprint(&self) -> String {
        self.fingerprint.clone()
    }

    fn map_size(&self, width: usize, height: usize) -> DynResult<(usize, usize)> {
        vs_dynamics::extractor::check_image_size(width, height)?;
        Ok(self.map)
    }

    fn extract_frames(&mut self, frames: Frames<'_>, out: &mut [FeatureMaps]) -> DynResult<()> {
        let (images, width, height) = (frames.images, frames.width, frames.height);
        let mut head = Vec::with_capacity(16);
        head.extend_from_slice(REQ);
        for v in [images.len(), height, width] {
            head.extend_from_slice(&u32_of(v, "feature request size")?.to_le_bytes());
        }
        let sent = (|| -> std::io::Result<()> {
            self.stdin.write_all(&head)?;
            for im in images {
                self.stdin.write_all(im)?;
            }
            self.stdin.flush()
        })();
        sent.map_err(|e| self.protocol(format!("sending frames: {e} (did it crash?)")))?;
        let mut magic = [0u8; 4];
        self.stdout
            .read_exact(&mut magic)
            .map_err(|e| self.protocol(format!("reading the response: {e} (did it crash?)")))?;
        if &magic != RESP {
            return Err(self.protocol(format!("bad response magic {magic:?}")));
        }
        let [status] = self.read_u32s::<1>()?;
        if status != 0 {
            let [len] = self.read_u32s::<1>()?;
            let mut msg = vec![0u8; len as usize];
            self.stdout
                .read_exact(&mut msg)
                .map_err(|e| self.protocol(format!("reading an error message: {e}")))?;
            return Err(self.protocol(String::from_utf8_lossy(&msg).into_owned()));
        }
        let [n, c, fh, fw] = self.read_u32s::<4>()?.map(|v| v as usize);
        if n != images.len() || c != self.channels || (fh, fw) != self.map {
            return Err(self.protocol(format!(
                "answered ({n}, {c}, {fh}, {fw}) for {} frames, expected ({}, {}, {}, {})",
                images.len(),
                images.len(),
                self.channels,
                self.map.0,
                self.map.1
            )));
        }
        let plane = c * fh * fw;
        self.bytes.resize(n * plane * 4, 0);
        let mut bytes = std::mem::take(&mut self.bytes);
        let read = self.stdout.read_exact(&mut bytes);
        if let Err(e) = read {
            self.bytes = bytes;
            return Err(self.protocol(format!("reading features: {e}")));
        }
        for (o, chunk) in out.iter_mut().zip(bytes.chunks_exact(plane * 4)) {
            reshape(o, c, fh, fw);
            for (v, b) in o.data.iter_mut().zip(chunk.chunks_exact(4)) {
                *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            if let Some(i) = o.data.iter().position(|v| !v.is_finite()) {
                self.bytes = bytes;
                return Err(self.protocol(format!("non-finite feature value at index {i}")));
            }
        }
        self.bytes = bytes;
        Ok(())
    }
}

impl Drop for TorchSidecar {
    fn drop(&mut self) {
        let mut bye = Vec::with_capacity(16);
        bye.extend_from_slice(REQ);
        bye.extend_from_slice(&[0u8; 12]);
        let _ = self.stdin.write_all(&bye);
        let _ = self.stdin.flush();
        // Give it a moment to exit cleanly, then make sure it is gone.
        for _ in 0..50 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
