//! The artifact cache (`runs/cache`: data sets, features, models, addressed by the hash of
//! the settings that made them), safe to share between processes and self-repairing:
//!
//! * files are written to a temporary and renamed, so no reader ever sees a partial file;
//! * a process that builds an artifact holds an exclusive lock on `.NAME.lock` (`flock`: the
//!   kernel releases it when the process dies, even by SIGKILL), and a second process that
//!   needs the same artifact waits for it, then loads the first one's file instead of building
//!   and writing it again;
//! * beside each file it builds it writes `NAME.sha256`, the file's digest; a file whose bytes
//!   no longer match it, or that its loader refuses (truncated, corrupt header, NaN weights,
//!   the wrong frame count), is reported in one line, renamed to `NAME.corrupt-<unix seconds>`
//!   and rebuilt. (Files from builds before the digests existed are checked by their loaders.)

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use sha2::{Digest, Sha256};

/// How [`load_or_build`] got its artifact.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Obtained {
    /// Loaded from the cache (possibly after waiting for another process to build it).
    Reused,
    /// Built here and written to the cache.
    Built,
    /// The cached file was corrupt: moved aside, then built here.
    Repaired,
}

impl Obtained {
    /// Whether this call built the artifact.
    pub fn built(self) -> bool {
        self != Obtained::Reused
    }
}

/// An exclusive advisory lock on a file (`flock`), released on drop or when the process dies.
#[derive(Debug)]
pub struct FileLock {
    _file: File,
    path: PathBuf,
}

#[cfg(unix)]
fn flock(file: &File, nonblocking: bool) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    let op = libc::LOCK_EX | if nonblocking { libc::LOCK_NB } else { 0 };
    loop {
        // SAFETY: flock on a file descriptor this File owns; no memory is passed.
        if unsafe { libc::flock(file.as_raw_fd(), op) } == 0 {
            return Ok(true);
        }
        let e = std::io::Error::last_os_error();
        match e.kind() {
            std::io::ErrorKind::Interrupted => continue,
            std::io::ErrorKind::WouldBlock if nonblocking => return Ok(false),
            _ => return Err(e),
        }
    }
}

#[cfg(not(unix))]
fn flock(_file: &File, _nonblocking: bool) -> std::io::Result<bool> {
    // No advisory locks: concurrent builders may both build (the renames keep files whole).
    Ok(true)
}

impl FileLock {
    fn open(path: &Path) -> Result<File> {
        std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(path)
            .with_context(|| format!("opening lock file {}", path.display()))
    }

    /// Take the lock, waiting for its holder (saying so on stderr) if there is one.
    pub fn acquire(path: &Path, what: &str) -> Result<Self> {
        let file = Self::open(path)?;
        if !flock(&file, true).with_context(|| format!("locking {}", path.display()))? {
            eprintln!(
                "{what}: waiting for another process ({} is locked)",
                path.display()
            );
            flock(&file, false).with_context(|| format!("locking {}", path.display()))?;
        }
        Ok(Self {
            _file: file,
            path: path.to_path_buf(),
        })
    }

    /// Take the lock if nobody holds it.
    pub fn try_acquire(path: &Path) -> Result<Option<Self>> {
        let file = Self::open(path)?;
        Ok(flock(&file, true)
            .with_context(|| format!("locking {}", path.display()))?
            .then(|| Self {
                _file: file,
                path: path.to_path_buf(),
            }))
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// `path` with `suffix` appended to its file name.
fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(suffix);
    path.with_file_name(name)
}

/// The lock file of a cache entry (hidden: `.NAME.lock`; never removed, since removing a
/// lock file that another process has open would let a third one lock a new file).
pub fn lock_path(path: &Path) -> PathBuf {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    path.with_file_name(format!(".{name}.lock"))
}

/// The digest file of a cache entry.
pub fn digest_path(path: &Path) -> PathBuf {
    sibling(path, ".sha256")
}

/// SHA-256 of a file's bytes, hex.
pub fn file_sha256(path: &Path) -> Result<String> {
    let mut f = File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Record the digest of the cache file `path` (written atomically beside it).
pub fn write_digest(path: &Path) -> Result<()> {
    let d = file_sha256(path)?;
    vs_dynamics::write_atomic(&digest_path(path), format!("{d}\n").as_bytes())
        .with_context(|| format!("writing the digest of {}", path.display()))
}

/// What a look at a cache entry found.
enum Probe<T> {
    Missing,
    Found(T),
    Corrupt(anyhow::Error),
}

fn probe<T>(path: &Path, load: &dyn Fn(&Path) -> Result<T>) -> Probe<T> {
    if !path.exists() {
        return Probe::Missing;
    }
    let digest = digest_path(path);
    if let Ok(want) = std::fs::read_to_string(&digest) {
        match file_sha256(path) {
            Ok(got) if got == want.trim() => {}
            Ok(_) => {
                return Probe::Corrupt(anyhow::anyhow!(
                    "its SHA-256 differs from the one recorded in {} when it was built",
                    digest.display()
                ))
            }
            Err(e) => return Probe::Corrupt(e),
        }
    }
    match load(path) {
        Ok(t) => Probe::Found(t),
        Err(e) => Probe::Corrupt(e),
    }
}

/// One line (error chains joined, no newlines).
fn one_line(e: &anyhow::Error) -> String {
    format!("{e:#}").replace('\n', " ")
}

/// Move the corrupt cache file `path` aside (to `NAME.corrupt-<unix seconds>`) and say so in
/// one line; its digest file is removed. Returns the new name.
pub fn quarantine(path: &Path, why: &anyhow::Error, what: &str) -> Result<PathBuf> {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let mut aside = sibling(path, &format!(".corrupt-{secs}"));
    let mut n = 1;
    while aside.exists() {
        aside = sibling(path, &format!(".corrupt-{secs}-{n}"));
        n += 1;
    }
    std::fs::rename(path, &aside).with_context(|| {
        format!(
            "moving the corrupt {what} {} aside to {}",
            path.display(),
            aside.display()
        )
    })?;
    let _ = std::fs::remove_file(digest_path(path));
    eprintln!(
        "{what}: cached {} is corrupt ({}); moved it to {} and rebuilding",
        path.display(),
        one_line(why),
        aside.display()
    );
    Ok(aside)
}

/// The artifact cached at `path`: loaded by `load` when the file is there and sound, else
/// built by `build` (which must write it to `path`) under the entry's lock, then its digest
/// recorded. A corrupt file is moved aside ([`quarantine`]) and rebuilt; a process that finds
/// another one building the same entry waits and loads its result.
pub fn load_or_build<T>(
    path: &Path,
    what: &str,
    load: &dyn Fn(&Path) -> Result<T>,
    build: &mut dyn FnMut() -> Result<T>,
) -> Result<(T, Obtained)> {
    // The common case takes no lock: files appear whole, by rename.
    if let Probe::Found(t) = probe(path, load) {
        return Ok((t, Obtained::Reused));
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let _lock = FileLock::acquire(&lock_path(path), what)?;
    // Look again: another process may have built it while this one waited.
    let repaired = match probe(path, load) {
        Probe::Found(t) => return Ok((t, Obtained::Reused)),
        Probe::Missing => false,
        Probe::Corrupt(e) => {
            quarantine(path, &e, what)?;
            true
        }
    };
    let t = build()?;
    write_digest(path)?;
    Ok((
        t,
        if repaired {
            Obtained::Repaired
        } else {
            Obtained::Built
        },
    ))
}
