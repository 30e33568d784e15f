//! Per-operation profile of one bootstrap: how many key switches, diagonal encodings and plaintext
//! products each phase does, at which level, and the wall time they take. Recorded process-wide (the
//! circuit runs independent operations side by side on rayon's threads) only while
//! `Bootstrapper::bootstrap_profiled` runs, so the ordinary path pays one atomic load per operation.
//! Each phase also gets one entry `PHASE_TOTAL` with the phase's wall time and the process's CPU time
//! over all threads: their ratio is how many cores the phase kept busy.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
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
    /// CPU time of the thread that issued the operation: with a one-thread pool the whole operation runs
    /// there, so this is the operation's own cost even on a loaded machine (with more threads it is only
    /// that thread's part). For `PHASE_TOTAL` entries: the process's CPU time over all threads.
    pub cpu_ms: f64,
}

/// The op name of a phase's whole-phase entry (wall time and process CPU time of all threads).
pub const PHASE_TOTAL: &str = "whole phase (cpu = process, all threads)";

#[derive(Default)]
struct Recorder {
    phase: &'static str,
    /// When the running phase started: wall clock and process CPU time.
    phase_start: Option<(Instant, Option<cpu_time::ProcessTime>)>,
    entries: BTreeMap<(&'static str, &'static str, usize), (usize, f64, f64)>,
}

static RECORDER: Mutex<Option<Recorder>> = Mutex::new(None);
/// Whether `RECORDER` holds a recording (read without the lock on every operation).
static RECORDING: AtomicBool = AtomicBool::new(false);

fn with_recorder(f: impl FnOnce(&mut Recorder)) {
    // A poisoned lock only means a panic elsewhere while recording: the entries are still usable.
    let mut guard = RECORDER.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(rec) = guard.as_mut() {
        f(rec);
    }
}

/// Starts recording (discarding an unfinished recording). One recording at a time per process: the
/// profiled bootstrap is the benchmark's only work.
pub(crate) fn start() {
    let mut guard = RECORDER.lock().unwrap_or_else(|e| e.into_inner());
    *guard = Some(Recorder::default());
    RECORDING.store(true, Ordering::Release);
}

/// Stops recording and returns the entries in phase order of first appearance, then op and level.
pub(crate) fn finish(phase_order: &[&str]) -> Vec<ProfileEntry> {
    set_phase("");
    RECORDING.store(false, Ordering::Release);
    let rec = RECORDER.lock().unwrap_or_else(|e| e.into_inner()).take();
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

/// Closes the running phase (its `PHASE_TOTAL` entry) and names the phase that later records belong to
/// ("" for none).
pub(crate) fn set_phase(phase: &'static str) {
    if !recording() {
        return;
    }
    let now = (Instant::now(), cpu_time::ProcessTime::try_now().ok());
    with_recorder(|rec| {
        if let Some((wall, cpu)) = rec.phase_start.take() {
            if !rec.phase.is_empty() {
                let cpu = match (cpu, now.1) {
                    (Some(a), Some(b)) => b.duration_since(a).as_secs_f64(),
                    _ => f64::NAN,
                };
                let e = rec
                    .entries
                    .entry((rec.phase, PHASE_TOTAL, 0))
                    .or_insert((0, 0.0, 0.0));
                e.0 += 1;
                e.1 += now.0.duration_since(wall).as_secs_f64();
                e.2 += cpu;
            }
        }
        rec.phase = phase;
        rec.phase_start = Some(now);
    });
}

fn add(op: &'static str, level: usize, count: usize, secs: f64, cpu: f64) {
    with_recorder(|rec| {
        let e = rec
            .entries
            .entry((rec.phase, op, level))
            .or_insert((0, 0.0, 0.0));
        e.0 += count;
        e.1 += secs;
        e.2 += cpu;
    });
}

fn recording() -> bool {
    RECORDING.load(Ordering::Acquire)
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
