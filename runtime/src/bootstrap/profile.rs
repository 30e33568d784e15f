//! Per-operation profile of one bootstrap: how many key switches, diagonal encodings and plaintext
//! products each phase does, at which level, and the wall time they take. Recorded on the calling thread
//! (the bootstrap's operations are issued from one thread; rayon parallelises inside them), only while
//! `Bootstrapper::bootstrap_profiled` runs, so the ordinary path pays one thread-local check per operation.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

/// One line of the profile: an operation kind in a phase at a level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProfileEntry {
    pub phase: String,
    pub op: String,
    pub level: usize,
    pub count: usize,
    /// Wall time.
    pub ms: f64,
    /// CPU time of the calling thread: with a one-thread pool the whole operation runs there, so this is
    /// the operation's own cost even on a loaded machine (with more threads it is only this thread's part).
    pub cpu_ms: f64,
}

#[derive(Default)]
struct Recorder {
    phase: &'static str,
    entries: BTreeMap<(&'static str, &'static str, usize), (usize, f64, f64)>,
}

thread_local! {
    static RECORDER: RefCell<Option<Recorder>> = const { RefCell::new(None) };
}

/// Starts recording on this thread (discarding an unfinished recording).
pub(crate) fn start() {
    RECORDER.with(|r| *r.borrow_mut() = Some(Recorder::default()));
}

/// Stops recording and returns the entries in phase order of first appearance, then op and level.
pub(crate) fn finish(phase_order: &[&str]) -> Vec<ProfileEntry> {
    let rec = RECORDER.with(|r| r.borrow_mut().take());
    let Some(rec) = rec else { return Vec::new() };
    let mut out: Vec<ProfileEntry> = rec
        .entries
        .into_iter()
        .map(|((phase, op, level), (count, secs, cpu))| ProfileEntry {
            phase: phase.to_string(),
            op: op.to_string(),
            level,
            count,
            ms: secs * 1e3,
            cpu_ms: cpu * 1e3,
        })
        .collect();
    let rank = |p: &str| {
        phase_order
            .iter()
            .position(|q| *q == p)
            .unwrap_or(usize::MAX)
    };
    out.sort_by(|a, b| {
        rank(&a.phase)
            .cmp(&rank(&b.phase))
            .then_with(|| a.op.cmp(&b.op))
            .then_with(|| b.level.cmp(&a.level))
    });
    out
}

/// Names the phase that later records belong to.
pub(crate) fn set_phase(phase: &'static str) {
    RECORDER.with(|r| {
        if let Some(rec) = r.borrow_mut().as_mut() {
            rec.phase = phase;
        }
    });
}

fn add(op: &'static str, level: usize, count: usize, secs: f64, cpu: f64) {
    RECORDER.with(|r| {
        if let Some(rec) = r.borrow_mut().as_mut() {
            let e = rec
                .entries
                .entry((rec.phase, op, level))
                .or_insert((0, 0.0, 0.0));
            e.0 += count;
            e.1 += secs;
            e.2 += cpu;
        }
    });
}

fn recording() -> bool {
    RECORDER.with(|r| r.borrow().is_some())
}

/// Runs `f`, recording it as `count` operations `op` at `level` (with its wall time) when recording.
pub(crate) fn timed<T>(op: &'static str, level: usize, count: usize, f: impl FnOnce() -> T) -> T {
    if !recording() {
        return f();
    }
    let start = Instant::now();
    let cpu_start = cpu_time::ThreadTime::try_now().ok();
    let out = f();
    let cpu = cpu_start.map_or(f64::NAN, |c| c.elapsed().as_secs_f64());
    add(op, level, count, start.elapsed().as_secs_f64(), cpu);
    out
}

/// The entries summed per (phase, op) over levels (level 0 in the result).
pub fn totals(entries: &[ProfileEntry]) -> Vec<ProfileEntry> {
    let mut out: Vec<ProfileEntry> = Vec::new();
    for e in entries {
        match out.iter_mut().find(|t| t.phase == e.phase && t.op == e.op) {
            Some(t) => {
                t.count += e.count;
                t.ms += e.ms;
                t.cpu_ms += e.cpu_ms;
            }
            None => out.push(ProfileEntry {
                level: 0,
                ..e.clone()
            }),
        }
    }
    out
}
