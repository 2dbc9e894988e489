//! The unit tests of `cache` (src/cache.rs), through its public interface.

use anyhow::Result;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use vs_experiment::cache::*;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vs-cache-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A loader that accepts files holding "ok:<text>".
fn load(p: &Path) -> Result<String> {
    let s = std::fs::read_to_string(p)?;
    s.strip_prefix("ok:")
        .map(str::to_string)
        .ok_or_else(|| anyhow::anyhow!("bad magic"))
}

#[test]
fn builds_once_then_reuses_and_repairs_corrupt_files() {
    let d = tmp("repair");
    let p = d.join("model-1.safetensors");
    let builds = AtomicUsize::new(0);
    let mut build = || {
        builds.fetch_add(1, Ordering::SeqCst);
        vs_dynamics::write_atomic(&p, b"ok:weights")?;
        Ok("weights".to_string())
    };
    let (v, how) = load_or_build(&p, "model", &load, &mut build).unwrap();
    assert_eq!((v.as_str(), how), ("weights", Obtained::Built));
    assert!(digest_path(&p).exists());
    let (_, how) = load_or_build(&p, "model", &load, &mut build).unwrap();
    assert_eq!(how, Obtained::Reused);
    assert_eq!(builds.load(Ordering::SeqCst), 1);
    // A file its loader refuses, and a file its loader accepts but whose bytes changed
    // (a bit flip no format check sees): both moved aside and rebuilt.
    for bad in [&b"garbage"[..], &b"ok:weightz"[..]] {
        std::fs::write(&p, bad).unwrap();
        let (v, how) = load_or_build(&p, "model", &load, &mut build).unwrap();
        assert_eq!((v.as_str(), how), ("weights", Obtained::Repaired));
        assert_eq!(load(&p).unwrap(), "weights");
    }
    assert_eq!(builds.load(Ordering::SeqCst), 3);
    let aside: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".corrupt-"))
        .collect();
    assert_eq!(aside.len(), 2, "{aside:?}");
    // A file without a digest (an older cache) is trusted if it loads.
    std::fs::remove_file(digest_path(&p)).unwrap();
    std::fs::write(&p, "ok:legacy").unwrap();
    let (v, how) = load_or_build(&p, "model", &load, &mut build).unwrap();
    assert_eq!((v.as_str(), how), ("legacy", Obtained::Reused));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn concurrent_builders_of_one_entry_build_it_once() {
    let d = tmp("concurrent");
    let p = Arc::new(d.join("data-1.safetensors"));
    let builds = Arc::new(AtomicUsize::new(0));
    let threads: Vec<_> = (0..4)
        .map(|_| {
            let (p, builds) = (p.clone(), builds.clone());
            std::thread::spawn(move || {
                let mut build = || {
                    builds.fetch_add(1, Ordering::SeqCst);
                    std::thread::sleep(std::time::Duration::from_millis(100));
                    vs_dynamics::write_atomic(&p, b"ok:data")?;
                    Ok("data".to_string())
                };
                load_or_build(&p, "data", &load, &mut build).unwrap()
            })
        })
        .collect();
    let got: Vec<_> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    // flock locks belong to open file descriptions, so threads exclude each other as
    // processes do.
    assert_eq!(builds.load(Ordering::SeqCst), 1);
    assert!(got.iter().all(|(v, _)| v == "data"));
    assert_eq!(got.iter().filter(|(_, how)| how.built()).count(), 1);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_lock_held_elsewhere_is_seen_and_released_on_drop() {
    let d = tmp("lock");
    let l = d.join("x.lock");
    let held = FileLock::try_acquire(&l).unwrap().unwrap();
    assert!(FileLock::try_acquire(&l).unwrap().is_none());
    drop(held);
    assert!(FileLock::try_acquire(&l).unwrap().is_some());
    std::fs::remove_dir_all(&d).unwrap();
}
