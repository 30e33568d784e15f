//! `calibrate`: runs the reference interpreter over the calibration frames and records the range of
//! every IR value. The approximations (CompG ReLU, Tanh) are fitted on these ranges, widened by
//! `--range-margin`.

use std::collections::BTreeMap;

use fhec_ir::interpret_trace;
use rayon::prelude::*;

use crate::error::CompileError;
use crate::pass::Pass;
use crate::state::{CompileState, Range};

type RangeMap = BTreeMap<fhec_ir::ValueId, Range>;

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
        // Frames are independent: each thread interprets some and keeps its own ranges, then the
        // per-thread ranges are merged (min/max commute, so the result does not depend on the split).
        let graph = &state.graph;
        let ranges = state
            .calibration
            .par_iter()
            .map(|frame| -> Result<RangeMap, CompileError> {
                let trace = interpret_trace(graph, frame)?;
                Ok(trace
                    .iter()
                    .map(|(v, t)| {
                        let (min, max) = t
                            .data
                            .iter()
                            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                                (a.min(x), b.max(x))
                            });
                        (*v, Range { min, max })
                    })
                    .collect())
            })
            .try_reduce(RangeMap::new, |mut a, b| {
                for (v, r) in b {
                    let e = a.entry(v).or_insert(r);
                    e.min = e.min.min(r.min);
                    e.max = e.max.max(r.max);
                }
                Ok(a)
            })?;
        state.ranges = Some(ranges);
        Ok(())
    }
}
