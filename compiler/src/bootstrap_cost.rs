//! The time of a bootstrap by its slot count: sparse-slot circuits for values that repeat every few
//! slots (docs/compiler.md, "Sparse-slot bootstraps").
//!
//! A value whose slots repeat every p slots is a sparse packing of p slots, which the runtime refreshes
//! with a circuit over n >= p slots (`fhec_runtime::bootstrap::BootstrapPreset::with_log_slots`; the
//! same chain, keys of the same shape and the same output level for every n). Its cost, as a fraction
//! of the full-slot bootstrap, has three parts, measured at N = 2^16 (BOOT_N16_L10 and its S6 and S9
//! variants, one thread, process CPU of each phase, `bootstrap_bench --profile --threads 1`, same
//! binary, 07:23-07:26 UTC, load 5.4-7.1; docs/bootstrapping.md has the table):
//! - a fixed part, the same circuit at every slot count: ModRaise and EvalMod, 0.247 (5.1 of 20.6 s);
//! - the trace, log2(N/2n) rotations at the top level, 0.0107 each (0.22 s);
//! - the two DFTs, over 2n slots: 0.216 at n = 2^6, 0.320 at 2^7, 0.358 at 2^9, 0.759 at full
//!   packing (2^15), linear in log2(n) between the measured sizes (and below 2^6 with the slope of
//!   2^6..2^7, never below a tenth of the 2^6 figure).
//!
//! The model predicts 0.669, 0.653 and 0.559 at 2^9, 2^7 and 2^6 against 0.690, 0.668 and 0.550
//! measured (S7: 13.77 s at 07:30 UTC, same binary and load).

use crate::cost::CostTable;

/// The smallest sparse slot count offered: the circuit merges log2(n) DFT stages into 3 levels per
/// transform, so n must have at least 3 stages (and 2^4 is the smallest preset, `BOOT_N16_L10_S4`).
pub const MIN_LOG_SLOTS: u32 = 4;

/// Fraction of a full bootstrap spent in ModRaise and EvalMod, whatever the slot count.
const FIXED: f64 = 0.247;
/// Fraction per trace rotation (one key switch at the top level).
const TRACE_ROTATION: f64 = 0.0107;
/// The DFTs' fraction at (log2 of the slots below full packing, fraction), measured points, from the
/// full packing down.
const DFT: [(u32, f64); 4] = [(0, 0.759), (6, 0.358), (8, 0.320), (9, 0.216)];

/// The DFTs' fraction `below` halvings under full packing (linear between the measured points).
fn dft_fraction(below: u32) -> f64 {
    let x = f64::from(below);
    for pair in DFT.windows(2) {
        let ((b0, f0), (b1, f1)) = (pair[0], pair[1]);
        if below <= b1 {
            let t = (x - f64::from(b0)) / f64::from(b1 - b0);
            return f0 + t * (f1 - f0);
        }
    }
    // Past the last point: the last segment's slope, never below a tenth of it.
    let ((b0, f0), (b1, f1)) = (DFT[DFT.len() - 2], DFT[DFT.len() - 1]);
    let slope = (f1 - f0) / f64::from(b1 - b0);
    (f1 + slope * (x - f64::from(b1))).max(f1 / 10.0)
}

/// Predicted time of a bootstrap over 2^`log_slots` slots in a ring of degree 2^`log_n`, as a fraction
/// of the full-slot (2^(log_n - 1)) bootstrap's.
pub fn sparse_fraction(log_n: u32, log_slots: u32) -> f64 {
    let full = log_n.saturating_sub(1);
    if log_slots >= full {
        return 1.0;
    }
    let below = full - log_slots;
    FIXED + TRACE_ROTATION * f64::from(below) + dft_fraction(below)
}

/// The slot counts a plan of `plan_slots` slots may bootstrap a value over, ascending: every power of
/// two from 2^MIN_LOG_SLOTS up to the plan's slot count (a bootstrap naming its slots only for the
/// smaller ones).
pub fn offered_slot_counts(plan_slots: usize) -> Vec<usize> {
    (MIN_LOG_SLOTS..usize::BITS)
        .map(|k| 1usize << k)
        .take_while(|&n| n <= plan_slots)
        .collect()
}

/// Whether the compiler names sparse slot counts. The runtime runs them (`exec::bootstraps`, keygen
/// and the executor from `PlanBootstraps`), and the compile report counts every circuit's keys
/// (`fhec compile` merges the key levels of each slot count the plan uses; tests/tests/
/// compiler_report_keys.rs checks the count against keygen's with sparse plans). Off, every bootstrap
/// is a full-slot one (correct for a periodic value too, only dearer).
pub const RUNTIME_RUNS_SPARSE: bool = true;

/// The slot count to bootstrap a value of `period` slots over in a plan of `plan_slots` slots:
/// `Some(n)` for a sparse-slot bootstrap (the smallest offered n that `period` divides, below the
/// plan's count), `None` for a full one.
pub fn choose_slots(period: usize, plan_slots: usize, log_n: u32) -> Option<usize> {
    offered_slot_counts(plan_slots)
        .into_iter()
        .find(|&n| n.is_multiple_of(period.max(1)))
        .filter(|&n| n < plan_slots && sparse_fraction(log_n, n.trailing_zeros()) <= MAX_FRACTION)
}

/// A sparse circuit is only used when predicted at least 1.3x cheaper than the full one: its extra
/// rotation keys are held for the whole run, and the circuits just below full packing (2^14, 2^13)
/// save 5-15% only (one or two DFT stages fewer, one or two trace rotations more).
const MAX_FRACTION: f64 = 1.0 / 1.3;

/// Gives every sparse-slot bootstrap of `instrs` the largest slot count any of them names: one sparse
/// circuit per plan. Why: each circuit brings its own rotation keys (BOOT_N16_L10 alone 27; with the
/// 2^9 circuit 36; with 2^9, 2^7 and 2^6 47, docs/bootstrapping.md), all held for the whole run, while
/// a smaller circuit saves little over the 2^9 one (0.668 and 0.550 of a full bootstrap against 0.690
/// at 2^7 and 2^6). Correct for every value: periods and slot counts are powers of two, so a period
/// that divides its own count divides the largest.
pub fn share_one_sparse_circuit(instrs: &mut [fhec_ir::plan::Instr]) {
    let Some(largest) = instrs.iter().filter_map(|i| i.op.bootstrap_slots()).max() else {
        return;
    };
    for ins in instrs {
        if let fhec_ir::plan::CtOp::Bootstrap { x, slots: Some(_) } = ins.op {
            ins.op = fhec_ir::plan::CtOp::bootstrap_over(x, Some(largest));
        }
    }
}

/// Predicted seconds of one bootstrap over `slots` (`None`: full) on `table`'s parameters.
pub fn bootstrap_seconds(table: &CostTable, slots: Option<usize>) -> f64 {
    let fraction = slots.map_or(1.0, |n| sparse_fraction(table.log_n, n.trailing_zeros()));
    table.bootstrap_seconds * fraction
}

/// What sparse-slot bootstraps over these slot counts save against pricing them at the full circuit
/// (which `cost::instrs_seconds` does): subtracted from it by the placement search.
pub fn sparse_savings(table: &CostTable, slots: impl IntoIterator<Item = usize>) -> f64 {
    slots
        .into_iter()
        .map(|n| bootstrap_seconds(table, None) - bootstrap_seconds(table, Some(n)))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_meets_its_measured_points() {
        // The measured fractions (process CPU, one thread, same binary): 2^9 14.23 / 20.62 s, 2^7
        // 13.77 / 20.62 s, 2^6 11.35 / 20.62 s. The model is a fit of three parts, within 5% of each.
        assert!((sparse_fraction(16, 15) - 1.0).abs() < 0.01);
        assert!((sparse_fraction(16, 9) - 0.690).abs() < 0.035);
        assert!((sparse_fraction(16, 6) - 0.550).abs() < 0.03);
        assert!((sparse_fraction(16, 7) - 0.668).abs() < 0.035);
        // Fewer slots are never predicted dearer than more down to 2^4 (the DFTs shrink faster
        // than the trace grows), and every sparse count is cheaper than full packing.
        for k in MIN_LOG_SLOTS..15 {
            assert!(sparse_fraction(16, k) < sparse_fraction(16, k + 1), "2^{k}");
        }
    }

    #[test]
    fn sparse_bootstraps_share_the_largest_circuit() {
        use fhec_ir::plan::{CtId, CtOp, Instr};
        let ins = |out: u32, op: CtOp| Instr {
            out: CtId(out),
            op,
            level: 0,
            log_scale: 40.0,
            node: None,
            free_after: Vec::new(),
        };
        let mut instrs = vec![
            ins(1, CtOp::bootstrap_over(CtId(0), Some(64))),
            ins(2, CtOp::bootstrap(CtId(1))),
            ins(3, CtOp::bootstrap_over(CtId(2), Some(512))),
            ins(4, CtOp::Neg { x: CtId(3) }),
        ];
        share_one_sparse_circuit(&mut instrs);
        let slots: Vec<Option<usize>> = instrs.iter().map(|i| i.op.bootstrap_slots()).collect();
        assert_eq!(
            slots,
            vec![Some(512), None, Some(512), None],
            "full ones stay full"
        );
    }

    #[test]
    fn the_chosen_count_is_the_smallest_multiple_of_the_period() {
        assert_eq!(choose_slots(512, 32768, 16), Some(512));
        assert_eq!(
            choose_slots(2, 32768, 16),
            Some(16),
            "below 2^4 the smallest"
        );
        assert_eq!(choose_slots(100, 32768, 16), None, "not a power of two");
        assert_eq!(choose_slots(32768, 32768, 16), None, "full: no slot count");
        // Half the slots saves ~5%: not worth a second set of keys.
        assert_eq!(choose_slots(16384, 32768, 16), None);
        assert_eq!(choose_slots(1024, 32768, 16), Some(1024));
        assert_eq!(choose_slots(8, 1024, 11), Some(16));
        assert_eq!(offered_slot_counts(32), vec![16, 32]);
    }
}
