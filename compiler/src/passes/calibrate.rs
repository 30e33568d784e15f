//! `calibrate`: runs the reference interpreter over the calibration frames and records the range of
//! every IR value. The approximations (CompG ReLU, Tanh) are fitted on these ranges, widened by
//! `--range-margin`.

use std::collections::BTreeMap;

use fhec_ir::interp::interpret_traces;
use rayon::prelude::*;

use crate::error::CompileError;
use crate::pass::Pass;
use crate::state::{CompileState, Range};

type RangeMap = BTreeMap<fhec_ir::ValueId, Range>;

/// Frames interpreted together (in lockstep): enough to read a large Dense layer's weights from
/// memory rarely, few enough that a chunk's traces (about 2 MB per frame on the full navigation
/// model) stay small, and enough chunks for every thread.
const FRAMES_PER_CHUNK: usize = 16;

/// Widens the range of `v` in `ranges` to hold `r`.
fn merge(ranges: &mut RangeMap, v: fhec_ir::ValueId, r: Range) {
    let e = ranges.entry(v).or_insert(r);
    e.min = e.min.min(r.min);
    e.max = e.max.max(r.max);
}

#[derive(Debug)]
pub struct Calibrate;

impl Pass for Calibrate {
    fn name(&self) -> &'static str {
        "calibrate"
    }
    fn doc(&self) -> &'static str {
        "record every value's range over the calibration frames"
    }
    fn run(&self, state: &mut CompileState) -> Result<(), CompileError> {
        if state.calibration.is_empty() {
            return Err(CompileError::NoCalibration);
        }
        // Frames are interpreted in chunks, in lockstep within a chunk (the interpreter then reads
        // a Dense layer's weights once per chunk, not once per frame); chunks run on the threads,
        // each keeps its own ranges, then they are merged (min/max commute, so the result does not
        // depend on the split).
        let graph = &state.graph;
        let ranges = state
            .calibration
            .par_chunks(FRAMES_PER_CHUNK)
            .map(|chunk| -> Result<RangeMap, CompileError> {
                let mut ranges = RangeMap::new();
                for trace in interpret_traces(graph, chunk)? {
                    for (v, t) in trace.iter() {
                        let (min, max) = t
                            .data
                            .iter()
                            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                                (a.min(x), b.max(x))
                            });
                        merge(&mut ranges, *v, Range { min, max });
                    }
                }
                Ok(ranges)
            })
            .try_reduce(RangeMap::new, |mut a, b| {
                for (v, r) in b {
                    merge(&mut a, v, r);
                }
                Ok(a)
            })?;
        state.ranges = Some(ranges);
        Ok(())
    }
}
