//! Solver buffers kept between solves.
//!
//! A VO tracker calls the solver every frame on windows of nearly the same size. Fresh
//! multi-megabyte buffers per call come from `mmap` and are faulted in and zeroed page by page
//! (measured on the 10-keyframe window with 3-D points: about 2 ms of a 9 ms solve), so a
//! finished solve hands its buffers back to a small pool and the next solve of the same point
//! model reuses them. Every buffer is resized and overwritten (or zeroed) before use, so the
//! results do not depend on what a buffer held before (tested).

use super::schur::{DenseStep, Linearization, Structure};
use std::any::Any;
use std::sync::Mutex;

/// Workspaces larger than this are dropped instead of pooled (a global BA's buffers are not
/// kept resident after it returns).
pub const MAX_POOLED_BYTES: usize = 32 << 20;
/// At most this many workspaces are kept (one per concurrently solving thread is enough).
const MAX_POOLED: usize = 4;

static POOL: Mutex<Vec<Box<dyn Any + Send>>> = Mutex::new(Vec::new());

/// The linearisations at the current and the candidate state, and the dense reduced system.
pub struct Workspace<const D: usize> {
    pub lin: Linearization<D>,
    pub cand: Linearization<D>,
    pub dense: Option<DenseStep<D>>,
}

impl<const D: usize> Workspace<D> {
    /// A workspace sized for `st`, from the pool when one of this point model is there.
    pub fn take(st: &Structure, dense: bool) -> Self {
        let pooled = {
            let mut pool = POOL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            pool.iter().position(|w| (**w).is::<Self>()).map(|i| pool.swap_remove(i))
        };
        match pooled.and_then(|w| w.downcast::<Self>().ok()) {
            Some(mut ws) => {
                ws.lin.reset(st);
                ws.cand.reset(st);
                match (&mut ws.dense, dense) {
                    (Some(d), true) => d.reset(st),
                    (slot, true) => *slot = Some(DenseStep::new(st)),
                    (slot, false) => *slot = None,
                }
                *ws
            }
            None => Workspace {
                lin: Linearization::new(st),
                cand: Linearization::new(st),
                dense: dense.then(|| DenseStep::new(st)),
            },
        }
    }

    pub fn heap_bytes(&self) -> usize {
        self.lin.heap_bytes() + self.cand.heap_bytes() + self.dense.as_ref().map_or(0, |d| d.heap_bytes())
    }

    /// Returns the buffers to the pool (or drops them when too large or the pool is full).
    pub fn give_back(self) {
        if self.heap_bytes() > MAX_POOLED_BYTES {
            return;
        }
        let mut pool = POOL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if pool.len() < MAX_POOLED {
            pool.push(Box::new(self));
        }
    }
}
