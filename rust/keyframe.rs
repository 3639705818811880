//! Keyframe policy and sliding-window bookkeeping (paper §4, "Keyframes and Optimization").
//!
//! A tracked frame becomes a keyframe when
//! 1. its parallax to the last keyframe exceeds `parallax_px` (30 px in the paper), or
//! 2. none of the last `max_skipped` frames (3 in the paper) is a keyframe,
//!
//! and, optionally (off by default), when fewer than `min_tracked_ratio` of the last
//! keyframe's features are still tracked. The window keeps the newest `capacity` keyframes
//! (W = 10); the oldest slides out when a new one arrives. Evicted keyframes stay in the
//! history (their poses are kept for the trajectory and for loop closure). The window only
//! holds frame ids; poses and points live in the Python Point-Frame Graph.

use crate::error::{Error, Result};
use std::collections::VecDeque;

/// Why a frame did (or did not) become a keyframe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reason {
    /// The first tracked frame after a (re-)initialisation: nothing to compare with.
    First,
    /// Parallax to the last keyframe above the threshold.
    Parallax,
    /// None of the last `max_skipped` frames was a keyframe.
    Interval,
    /// Too few of the last keyframe's features survive.
    WeakTracking,
    /// Not a keyframe.
    None,
}

impl Reason {
    pub fn as_str(&self) -> &'static str {
        match self {
            Reason::First => "first",
            Reason::Parallax => "parallax",
            Reason::Interval => "interval",
            Reason::WeakTracking => "weak_tracking",
            Reason::None => "none",
        }
    }
}

/// The keyframe decision for one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    pub is_keyframe: bool,
    pub reason: Reason,
}

/// The keyframe rules' thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Policy {
    /// Parallax (median pixel displacement to the last keyframe) above which a frame is kept.
    pub parallax_px: f64,
    /// A frame is kept when this many frames in a row were not keyframes (≥ 1).
    pub max_skipped: usize,
    /// A frame is kept when the fraction of tracked features falls below this (0 = off).
    pub min_tracked_ratio: f64,
}

impl Default for Policy {
    fn default() -> Self {
        Policy { parallax_px: 30.0, max_skipped: 3, min_tracked_ratio: 0.0 }
    }
}

impl Policy {
    pub fn validate(&self) -> Result<()> {
        if !(self.parallax_px.is_finite() && self.parallax_px > 0.0) {
            return Err(Error::invalid("parallax_px", format!("finite and > 0, got {}", self.parallax_px)));
        }
        if self.max_skipped == 0 {
            return Err(Error::invalid("max_skipped", "at least 1, got 0"));
        }
        if !(0.0..=1.0).contains(&self.min_tracked_ratio) {
            return Err(Error::invalid(
                "min_tracked_ratio",
                format!("in [0, 1], got {}", self.min_tracked_ratio),
            ));
        }
        Ok(())
    }

    /// The decision for a tracked frame.
    ///
    /// `parallax_px`: median displacement to the last keyframe (NaN when unknown, e.g. no
    /// common feature: then only the other rules apply); `skipped`: frames since the last
    /// keyframe that were not keyframes; `tracked_ratio`: fraction of the last keyframe's
    /// features still tracked; `has_keyframe`: whether there is a last keyframe at all.
    pub fn decide(&self, parallax_px: f64, skipped: usize, tracked_ratio: f64, has_keyframe: bool) -> Decision {
        let reason = if !has_keyframe {
            Reason::First
        } else if parallax_px > self.parallax_px {
            Reason::Parallax
        } else if skipped >= self.max_skipped {
            Reason::Interval
        } else if tracked_ratio < self.min_tracked_ratio {
            Reason::WeakTracking
        } else {
            Reason::None
        };
        Decision { is_keyframe: reason != Reason::None, reason }
    }
}

/// Median of the pixel displacements `‖b_i − a_i‖` between two matched pixel lists
/// (flat `[u0, v0, u1, v1, ...]`); `None` when empty. Non-finite pairs are ignored.
pub fn median_parallax(a: &[f64], b: &[f64]) -> Result<Option<f64>> {
    if a.len() != b.len() || !a.len().is_multiple_of(2) {
        return Err(Error::invalid(
            "pixels",
            format!("two lists of (u, v) pairs of equal length, got {} and {} values", a.len(), b.len()),
        ));
    }
    let mut d: Vec<f64> = a
        .chunks_exact(2)
        .zip(b.chunks_exact(2))
        .map(|(p, q)| ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt())
        .filter(|v| v.is_finite())
        .collect();
    if d.is_empty() {
        return Ok(None);
    }
    let mid = d.len() / 2;
    let (_, upper, _) = d.select_nth_unstable_by(mid, |x, y| x.total_cmp(y));
    let upper = *upper;
    if d.len() % 2 == 1 {
        return Ok(Some(upper));
    }
    let lower = d[..mid].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Ok(Some(0.5 * (lower + upper)))
}

/// What [`Window::step`] did with a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub decision: Decision,
    /// The keyframe that slid out of the window, if any.
    pub evicted: Option<u64>,
}

/// The sliding window of keyframes (frame ids, oldest first) and the keyframe history.
#[derive(Clone, Debug)]
pub struct Window {
    capacity: usize,
    policy: Policy,
    window: VecDeque<u64>,
    history: Vec<u64>,
    skipped: usize,
    last_frame: Option<u64>,
}

impl Window {
    pub fn new(capacity: usize, policy: Policy) -> Result<Self> {
        if capacity < 2 {
            return Err(Error::invalid("capacity", format!("at least 2 keyframes, got {capacity}")));
        }
        policy.validate()?;
        Ok(Window {
            capacity,
            policy,
            window: VecDeque::with_capacity(capacity + 1),
            history: Vec::new(),
            skipped: 0,
            last_frame: None,
        })
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn policy(&self) -> Policy {
        self.policy
    }

    /// Keyframes in the window, oldest first.
    pub fn keyframes(&self) -> Vec<u64> {
        self.window.iter().copied().collect()
    }

    /// Every keyframe ever kept, evicted ones included, in order.
    pub fn history(&self) -> &[u64] {
        &self.history
    }

    /// The newest keyframe (the reference of the next frame).
    pub fn reference(&self) -> Option<u64> {
        self.window.back().copied()
    }

    /// Frames pushed since the last keyframe that were not keyframes.
    pub fn skipped(&self) -> usize {
        self.skipped
    }

    pub fn len(&self) -> usize {
        self.window.len()
    }

    pub fn is_empty(&self) -> bool {
        self.window.is_empty()
    }

    /// Position of a keyframe in the window (0 = oldest).
    pub fn slot(&self, frame: u64) -> Option<usize> {
        self.window.iter().position(|&f| f == frame)
    }

    /// The decision for the next frame, without recording it.
    pub fn decide(&self, parallax_px: f64, tracked_ratio: f64) -> Decision {
        self.policy.decide(parallax_px, self.skipped, tracked_ratio, !self.window.is_empty())
    }

    /// Records a tracked frame; returns the keyframe evicted from the window, if any.
    /// Frame ids must increase.
    pub fn push(&mut self, frame: u64, is_keyframe: bool) -> Result<Option<u64>> {
        if let Some(last) = self.last_frame {
            if frame <= last {
                return Err(Error::invalid("frame", format!("ids must increase: {frame} after {last}")));
            }
        }
        self.last_frame = Some(frame);
        if !is_keyframe {
            self.skipped += 1;
            return Ok(None);
        }
        self.skipped = 0;
        self.window.push_back(frame);
        self.history.push(frame);
        if self.window.len() > self.capacity {
            return Ok(self.window.pop_front());
        }
        Ok(None)
    }

    /// [`Window::decide`] then [`Window::push`] with that decision.
    pub fn step(&mut self, frame: u64, parallax_px: f64, tracked_ratio: f64) -> Result<Step> {
        let decision = self.decide(parallax_px, tracked_ratio);
        let evicted = self.push(frame, decision.is_keyframe)?;
        Ok(Step { decision, evicted })
    }

    /// Removes a keyframe from the window (e.g. one the tracker discarded); it stays in the
    /// history. Returns whether it was there.
    pub fn remove(&mut self, frame: u64) -> bool {
        match self.slot(frame) {
            Some(i) => {
                self.window.remove(i);
                true
            }
            None => false,
        }
    }

    /// Empties the window for a re-initialisation; the history and the frame order are kept.
    pub fn reset(&mut self) {
        self.window.clear();
        self.skipped = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Window {
        Window::new(10, Policy::default()).unwrap()
    }

    #[test]
    fn first_frame_is_a_keyframe() {
        let w = paper();
        let d = w.decide(f64::NAN, 1.0);
        assert!(d.is_keyframe);
        assert_eq!(d.reason, Reason::First);
    }

    #[test]
    fn parallax_rule() {
        let mut w = paper();
        w.push(0, true).unwrap();
        assert!(!w.decide(29.9, 1.0).is_keyframe);
        assert!(!w.decide(30.0, 1.0).is_keyframe, "strictly greater than 30 px");
        let d = w.decide(30.1, 1.0);
        assert!(d.is_keyframe);
        assert_eq!(d.reason, Reason::Parallax);
        // Unknown parallax never triggers the parallax rule.
        assert!(!w.decide(f64::NAN, 1.0).is_keyframe);
    }

    #[test]
    fn none_of_the_last_three_frames_rule() {
        let mut w = paper();
        w.push(0, true).unwrap();
        // Frames 1, 2, 3 are not keyframes; then frame 4 must be one.
        for f in 1..=3 {
            let s = w.step(f, 0.0, 1.0).unwrap();
            assert!(!s.decision.is_keyframe, "frame {f}");
        }
        assert_eq!(w.skipped(), 3);
        let s = w.step(4, 0.0, 1.0).unwrap();
        assert!(s.decision.is_keyframe);
        assert_eq!(s.decision.reason, Reason::Interval);
        assert_eq!(w.skipped(), 0);
        assert_eq!(w.reference(), Some(4));
    }

    #[test]
    fn parallax_takes_precedence_and_resets_the_interval() {
        let mut w = paper();
        w.push(0, true).unwrap();
        w.step(1, 5.0, 1.0).unwrap();
        let s = w.step(2, 40.0, 1.0).unwrap();
        assert_eq!(s.decision.reason, Reason::Parallax);
        assert_eq!(w.skipped(), 0);
        assert!(!w.step(3, 1.0, 1.0).unwrap().decision.is_keyframe);
    }

    #[test]
    fn weak_tracking_rule_is_optional() {
        let mut w = Window::new(10, Policy { min_tracked_ratio: 0.5, ..Policy::default() }).unwrap();
        w.push(0, true).unwrap();
        assert!(!w.decide(1.0, 0.6).is_keyframe);
        assert_eq!(w.decide(1.0, 0.4).reason, Reason::WeakTracking);
        // Off by default.
        let mut p = paper();
        p.push(0, true).unwrap();
        assert!(!p.decide(1.0, 0.0).is_keyframe);
    }

    #[test]
    fn window_slides_and_keeps_the_history() {
        let mut w = paper();
        let mut evicted = Vec::new();
        for f in 0..25u64 {
            if let Some(e) = w.push(f, true).unwrap() {
                evicted.push(e);
            }
            assert!(w.len() <= 10);
        }
        assert_eq!(w.len(), 10);
        assert_eq!(w.keyframes(), (15..25).collect::<Vec<u64>>());
        assert_eq!(evicted, (0..15).collect::<Vec<u64>>());
        assert_eq!(w.history(), (0..25).collect::<Vec<u64>>().as_slice());
        assert_eq!(w.slot(15), Some(0));
        assert_eq!(w.slot(24), Some(9));
        assert_eq!(w.slot(3), None);
    }

    #[test]
    fn at_most_three_non_keyframes_in_a_row_over_a_long_run() {
        let mut w = paper();
        let mut run = 0;
        for f in 0..200u64 {
            let s = w.step(f, 2.0, 1.0).unwrap();
            if s.decision.is_keyframe {
                run = 0;
            } else {
                run += 1;
            }
            assert!(run <= 3);
        }
        // Every fourth frame is a keyframe: 0, 4, 8, ...
        assert_eq!(w.history().len(), 50);
        assert_eq!(w.keyframes(), (160..200).step_by(4).collect::<Vec<u64>>());
    }

    #[test]
    fn frame_ids_must_increase() {
        let mut w = paper();
        w.push(5, true).unwrap();
        assert!(w.push(5, false).is_err());
        assert!(w.push(4, true).is_err());
        assert!(w.push(6, false).is_ok());
    }

    #[test]
    fn reset_and_remove() {
        let mut w = paper();
        for f in 0..4 {
            w.push(f, true).unwrap();
        }
        assert!(w.remove(2));
        assert!(!w.remove(2));
        assert_eq!(w.keyframes(), vec![0, 1, 3]);
        w.push(4, false).unwrap();
        w.reset();
        assert!(w.is_empty());
        assert_eq!(w.skipped(), 0);
        assert_eq!(w.history(), &[0, 1, 2, 3]);
        assert_eq!(w.decide(0.0, 1.0).reason, Reason::First);
        // The frame order survives a reset.
        assert!(w.push(4, true).is_err());
        assert!(w.push(9, true).is_ok());
    }

    #[test]
    fn invalid_configuration() {
        assert!(Window::new(1, Policy::default()).is_err());
        for p in [
            Policy { parallax_px: 0.0, ..Policy::default() },
            Policy { parallax_px: f64::NAN, ..Policy::default() },
            Policy { max_skipped: 0, ..Policy::default() },
            Policy { min_tracked_ratio: 1.5, ..Policy::default() },
        ] {
            assert!(Window::new(10, p).is_err(), "{p:?}");
        }
    }

    #[test]
    fn median_parallax_values() {
        assert_eq!(median_parallax(&[], &[]).unwrap(), None);
        let a = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let b = [3.0, 4.0, 0.0, 1.0, 10.0, 0.0];
        assert_eq!(median_parallax(&a, &b).unwrap(), Some(5.0));
        let a4 = [0.0; 8];
        let b4 = [1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 4.0, 0.0];
        assert_eq!(median_parallax(&a4, &b4).unwrap(), Some(2.5));
        // NaN pairs are ignored.
        let bn = [f64::NAN, 0.0, 2.0, 0.0];
        assert_eq!(median_parallax(&[0.0; 4], &bn).unwrap(), Some(2.0));
        assert!(median_parallax(&[0.0; 4], &[0.0; 2]).is_err());
        assert!(median_parallax(&[0.0; 3], &[0.0; 3]).is_err());
    }
}
