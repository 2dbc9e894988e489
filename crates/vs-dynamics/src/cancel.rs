//! Cooperative cancellation of long work (training, data generation, rollouts).
//!
//! A caller that can be interrupted (the Python bindings on Ctrl-C) runs the work inside
//! [`scope`] with a [`CancelToken`]; long loops call [`cancelled`] once per iteration or step
//! on the thread that runs them and stop with an error when it turns true. Without a scope,
//! [`cancelled`] is always false, so plain Rust callers see no difference.

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A shared flag: once cancelled, every scope holding it reports [`cancelled`].
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A fresh, not cancelled token.
    pub fn new() -> Self {
        Self::default()
    }

    /// Ask the work to stop at its next check.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether [`CancelToken::cancel`] was called.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

thread_local! {
    static CURRENT: RefCell<Option<CancelToken>> = const { RefCell::new(None) };
}

/// Run `f` on this thread with `token` as the current cancellation token.
pub fn scope<R>(token: &CancelToken, f: impl FnOnce() -> R) -> R {
    let previous = CURRENT.with(|c| c.replace(Some(token.clone())));
    struct Restore(Option<CancelToken>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let p = self.0.take();
            CURRENT.with(|c| *c.borrow_mut() = p);
        }
    }
    let _restore = Restore(previous);
    f()
}

/// The current thread's token, to carry into work handed to another thread (e.g. a pool).
pub fn current() -> Option<CancelToken> {
    CURRENT.with(|c| c.borrow().clone())
}

/// Whether the current thread's work was asked to stop.
pub fn cancelled() -> bool {
    CURRENT.with(|c| c.borrow().as_ref().is_some_and(CancelToken::is_cancelled))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_nest_and_only_their_thread_sees_the_token() {
        assert!(!cancelled());
        let t = CancelToken::new();
        scope(&t, || {
            assert!(!cancelled());
            t.cancel();
            assert!(cancelled());
            let other = CancelToken::new();
            scope(&other, || assert!(!cancelled()));
            assert!(cancelled());
            std::thread::scope(|s| {
                s.spawn(|| assert!(!cancelled()));
            });
        });
        assert!(!cancelled());
    }
}
