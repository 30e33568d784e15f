//! Key liveness: the plan's own rotation keys are held only between their first and last use.
//!
//! The bootstrapping circuit's keys (its rotations, conjugation, relinearisation, encapsulation) are
//! used by every bootstrap and stay resident in the evaluator. Every other rotation key is a *window*
//! key: the executor reads it from the evaluation-keys file when the oldest instruction not yet run
//! needs it, and drops it when the last instruction that needs it has run. Instructions further ahead
//! join a parallel batch only if their window keys are already loaded, so the window grows in plan
//! order and peak key memory is the resident keys plus the widest in-order window.
//!
//! Under a byte budget (`ExecOptions::key_window_bytes`) a load that would exceed it first drops
//! loaded keys the batch does not need, the one used furthest in the future first; a dropped key is
//! read again from the file when the oldest instruction needs it. Reloaded keys are the same bytes, so
//! the ciphertexts do not depend on the budget (tested).

use std::collections::{HashMap, HashSet};
use std::time::Instant;

use fhec_ir::plan::{CtOp, Plan};
use rayon::prelude::*;

use crate::ckks::{Ciphertext, Evaluator, Parameters, SwitchingKey};
use crate::error::RuntimeError;
use crate::exec::client::ServedLevels;
use crate::exec::dataflow::Dataflow;
use crate::exec::error::ExecError;
use crate::exec::files::EvalKeyFile;
use crate::ring::automorphism::{galois_element_for_rotation, ntt_permutation};

/// The keys held for the whole run by an executor on a key file: relinearisation (tag 0),
/// conjugation, and the rotations every circuit phase's circuits use (all of the circuits' rotations
/// when the plan has one phase). A plan rotation by another key is a window key: in a phase whose
/// circuits hold its key the window uses the engine's instead of loading it.
pub(crate) fn resident_elements(
    params: &Parameters,
    circuit: Option<&crate::exec::bootstraps::PlanBootstraps>,
) -> HashSet<u64> {
    with_shared(params, circuit.map(|c| c.resident_rotations()))
}

/// The keys the engine holds in circuit phase `phase`: relinearisation, conjugation and the rotations
/// of the phase's circuits.
pub(crate) fn phase_elements(
    params: &Parameters,
    circuit: Option<&crate::exec::bootstraps::PlanBootstraps>,
    phase: usize,
) -> HashSet<u64> {
    with_shared(params, circuit.map(|c| c.phase_rotations(phase)))
}

/// Relinearisation, conjugation and the Galois elements of `rotations`.
fn with_shared(params: &Parameters, rotations: Option<Vec<i64>>) -> HashSet<u64> {
    let n = params.n();
    let mut keys: HashSet<u64> = [
        crate::exec::files::RELINEARIZATION_TAG,
        crate::ring::automorphism::galois_element_for_conjugation(n),
    ]
    .into_iter()
    .collect();
    keys.extend(
        rotations
            .unwrap_or_default()
            .into_iter()
            .map(|k| galois_element_for_rotation(k, n)),
    );
    keys
}

/// Which instructions need which window keys (the plan's rotation keys that are not resident).
#[derive(Debug)]
pub(crate) struct WindowUses {
    /// Per instruction, the window keys (Galois elements) its computation needs: a rotation's own, a
    /// hoist leader's whole group's; empty for everything else.
    pub needs: Vec<Vec<u64>>,
    /// Per window key, how many instructions need it.
    pub uses: HashMap<u64, usize>,
    /// Per window key, the instructions that need it, in plan order (for evicting the key used
    /// furthest in the future under a byte budget).
    pub used_at: HashMap<u64, Vec<usize>>,
}

impl WindowUses {
    /// The Galois elements `plan`'s rotations use that are not in `resident`, by instruction.
    pub fn new(plan: &Plan, params: &Parameters, flow: &Dataflow, resident: &HashSet<u64>) -> Self {
        let n = params.n();
        let element = |index: usize| match plan.instrs[index].op {
            CtOp::Rotate { steps, .. } => Some(galois_element_for_rotation(steps, n)),
            _ => None,
        };
        let mut needs = vec![Vec::new(); plan.instrs.len()];
        let mut uses: HashMap<u64, usize> = HashMap::new();
        let mut used_at: HashMap<u64, Vec<usize>> = HashMap::new();
        for (index, need) in needs.iter_mut().enumerate() {
            if flow.is_follower[index] {
                continue;
            }
            let Some(g) = element(index) else { continue };
            let mut group: Vec<u64> = std::iter::once(g)
                .chain(flow.followers[index].iter().filter_map(|&j| element(j)))
                .filter(|g| *g != 1 && !resident.contains(g))
                .collect();
            group.sort_unstable();
            group.dedup();
            for &g in &group {
                *uses.entry(g).or_default() += 1;
                used_at.entry(g).or_default().push(index);
            }
            *need = group;
        }
        Self {
            needs,
            uses,
            used_at,
        }
    }

    /// The first instruction at or after `from` that needs key `g` (`usize::MAX`: none).
    pub fn next_use(&self, g: u64, from: usize) -> usize {
        let at = self.used_at.get(&g).map_or(&[][..], Vec::as_slice);
        at.get(at.partition_point(|&i| i < from))
            .copied()
            .unwrap_or(usize::MAX)
    }

    /// The key to drop to make room, among `loaded`: not one `batch` needs, the one whose next use at
    /// or after the oldest instruction not yet run (`next`) is furthest (Belady's rule, which
    /// minimises the reloads of a known sequence of uses; ties to the larger element).
    pub fn victim(
        &self,
        loaded: impl Iterator<Item = u64>,
        batch: &[usize],
        next: usize,
    ) -> Option<u64> {
        loaded
            .filter(|g| !batch.iter().any(|&i| self.needs[i].contains(g)))
            .max_by_key(|&g| (self.next_use(g, next), g))
    }
}

/// Which keys a plan loads lazily from its key file, and who needs them.
#[derive(Debug)]
pub(crate) struct LazyKeys {
    pub file: EvalKeyFile,
    pub window: WindowUses,
    /// Per window key, its memory once loaded (keygen's level-truncated key, or cut to the plan's
    /// level: `served`; the budget's estimate before a load).
    pub sizes: HashMap<u64, u64>,
    /// The levels keys are held at (cut below the file's for a plan with several circuit phases).
    pub served: ServedLevels,
}

impl LazyKeys {
    /// The window keys of `plan` (see `WindowUses`). Refuses a file that lacks one (at open, not
    /// mid-run).
    pub fn new(
        plan: &Plan,
        params: &Parameters,
        flow: &Dataflow,
        resident: &HashSet<u64>,
        file: EvalKeyFile,
        served: ServedLevels,
    ) -> Result<Self, ExecError> {
        let window = WindowUses::new(plan, params, flow, resident);
        for (index, need) in window.needs.iter().enumerate() {
            if let Some(&g) = need.iter().find(|&&g| !file.has(g)) {
                return Err(ExecError::BadFile {
                    file: file.name().to_string(),
                    what: format!(
                        "holds no key for Galois element {g}, which instruction {index} rotates \
                         with; re-run fhec keygen for this plan"
                    ),
                });
            }
        }
        let sizes = crate::exec::client::rotation_key_sizes(plan, params, &served)?;
        Ok(Self {
            file,
            window,
            sizes,
            served,
        })
    }

    /// The memory key `g` takes once loaded (keygen's size; twice what the file stores for a key the
    /// plan does not predict).
    fn expanded_bytes(&self, g: u64) -> u64 {
        self.sizes
            .get(&g)
            .copied()
            .unwrap_or_else(|| 2 * self.file.stored_bytes(g))
    }
}

/// A window key with its NTT-domain permutation.
#[derive(Debug)]
struct WindowKey {
    key: SwitchingKey,
    perm: Vec<u32>,
}

/// The window keys loaded in one run.
#[derive(Debug, Default)]
pub(crate) struct KeyWindow {
    keys: HashMap<u64, WindowKey>,
    /// Per key, instructions not yet run that need it.
    remaining: HashMap<u64, usize>,
    bytes: u64,
    pub loads: usize,
    pub load_seconds: f64,
    pub peak_keys: usize,
    pub peak_bytes: u64,
    /// Most bytes of window keys to hold (None: no bound). A batch's own keys are always loaded, so
    /// a budget below one batch's need is exceeded by that need, not refused.
    budget: Option<u64>,
    /// Keys dropped for the budget while an instruction still to run needs them (each is read again
    /// at its next use).
    pub evictions: usize,
}

impl KeyWindow {
    pub fn new(lazy: Option<&LazyKeys>, budget: Option<u64>) -> Self {
        Self {
            remaining: lazy.map(|l| l.window.uses.clone()).unwrap_or_default(),
            budget,
            ..Self::default()
        }
    }

    /// Makes room for `incoming` bytes under the budget by dropping loaded keys `batch` does not need
    /// (`WindowUses::victim`).
    fn evict_for(&mut self, lazy: &LazyKeys, batch: &[usize], next: usize, incoming: u64) {
        let Some(budget) = self.budget else { return };
        while self.bytes + incoming > budget {
            let Some(g) = lazy.window.victim(self.keys.keys().copied(), batch, next) else {
                return;
            };
            if let Some(k) = self.keys.remove(&g) {
                self.bytes -= k.key.size_bytes() as u64;
                self.evictions += 1;
            }
        }
    }

    /// Whether every window key instruction `index` needs is loaded or held by `eval` (a circuit
    /// key of the current phase).
    pub fn ready(&self, lazy: Option<&LazyKeys>, index: usize, eval: &Evaluator) -> bool {
        lazy.is_none_or(|l| {
            l.window.needs[index]
                .iter()
                .all(|&g| self.keys.contains_key(&g) || eval.galois_key(g).is_some())
        })
    }

    /// Loads the window keys the instructions of a batch need that `eval` does not hold (in parallel:
    /// each load reads its item and expands the seeded half).
    pub fn load_for(
        &mut self,
        lazy: Option<&LazyKeys>,
        params: &Parameters,
        batch: &[usize],
        next: usize,
        eval: &Evaluator,
    ) -> Result<(), ExecError> {
        let Some(lazy) = lazy else { return Ok(()) };
        let mut wanted: Vec<u64> = batch
            .iter()
            .flat_map(|&i| lazy.window.needs[i].iter().copied())
            .filter(|&g| !self.keys.contains_key(&g) && eval.galois_key(g).is_none())
            .collect();
        if wanted.is_empty() {
            return Ok(());
        }
        wanted.sort_unstable();
        wanted.dedup();
        let incoming = wanted.iter().map(|&g| lazy.expanded_bytes(g)).sum();
        self.evict_for(lazy, batch, next, incoming);
        let start = Instant::now();
        let loaded = wanted
            .into_par_iter()
            .map(|g| {
                let key = lazy.file.load_up_to(g, lazy.served.in_window(g))?;
                let perm = ntt_permutation(params.eval_exponents(), g);
                Ok((g, WindowKey { key, perm }))
            })
            .collect::<Result<Vec<_>, ExecError>>()?;
        for (g, k) in loaded {
            self.bytes += k.key.size_bytes() as u64;
            self.keys.insert(g, k);
            self.loads += 1;
        }
        self.load_seconds += start.elapsed().as_secs_f64();
        self.peak_keys = self.peak_keys.max(self.keys.len());
        self.peak_bytes = self.peak_bytes.max(self.bytes);
        Ok(())
    }

    /// Instruction `index` has run: drops the keys nothing still needs.
    pub fn release(&mut self, lazy: Option<&LazyKeys>, index: usize) {
        let Some(lazy) = lazy else { return };
        for g in &lazy.window.needs[index] {
            if let Some(n) = self.remaining.get_mut(g) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    if let Some(k) = self.keys.remove(g) {
                        self.bytes -= k.key.size_bytes() as u64;
                    }
                }
            }
        }
    }

    /// Bytes of the keys loaded now.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    fn get(&self, g: u64) -> Option<(&SwitchingKey, &[u32])> {
        self.keys.get(&g).map(|k| (&k.key, k.perm.as_slice()))
    }
}

/// Rotations of `a` by each of `ks` sharing one decomposition, with keys from the window or, for the
/// resident ones, from `eval`: the evaluator's own kernels, so the results are the same ciphertexts as
/// `Evaluator::rotate_hoisted` with every key held (tested bit for bit).
pub(crate) fn rotate_hoisted_with(
    eval: &Evaluator,
    window: &KeyWindow,
    a: &Ciphertext,
    ks: &[i64],
) -> Result<Vec<Ciphertext>, RuntimeError> {
    eval.rotate_hoisted_with(a, ks, |g| window.get(g).or_else(|| eval.galois_key(g)))
}
