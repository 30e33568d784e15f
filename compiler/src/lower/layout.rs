//! Where a tensor's elements live in ciphertext slots (the contract between the lowerings).
//!
//! A tensor [C, H, W] (a flat vector is C = H = 1) may span several ciphertexts. Channel c sits in
//! ciphertext `cts[places[c].ct]`; its element (y, x) at slot `places[c].base + y * row_step + x *
//! col_step`. Gapped layouts (steps larger than the dense ones) are what a strided convolution
//! produces for free, and other channels may be multiplexed into the gaps. When `replica_period` is
//! smaller than the slot count, the whole pattern repeats every `replica_period` slots (the encryptor
//! replicates inputs so), which lets one rotation serve every replica.

use fhec_ir::plan::{CtId, PackedCt, SlotRun, TensorSignature};

/// Ciphertext and first slot of one channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChannelPlace {
    /// Index into [`GridLayout::cts`].
    pub ct: usize,
    pub base: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct GridLayout {
    pub cts: Vec<CtId>,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub row_step: usize,
    pub col_step: usize,
    pub places: Vec<ChannelPlace>,
    pub replica_period: usize,
}

impl GridLayout {
    /// `numel` elements at slots 0..numel of one ciphertext, repeated every `period` slots.
    pub fn flat(ct: CtId, numel: usize, period: usize) -> Self {
        Self {
            cts: vec![ct],
            channels: 1,
            height: 1,
            width: numel,
            row_step: numel.max(1),
            col_step: 1,
            places: vec![ChannelPlace { ct: 0, base: 0 }],
            replica_period: period,
        }
    }

    pub fn numel(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// (index into `cts`, slot) of element (c, y, x), in the first replica.
    pub fn slot(&self, c: usize, y: usize, x: usize) -> (usize, usize) {
        let p = self.places[c];
        (p.ct, p.base + y * self.row_step + x * self.col_step)
    }

    /// Checks that every element has its own slot inside the first replica. `Err` names the clash.
    pub fn validate(&self, slots: usize) -> Result<(), String> {
        if self.places.len() != self.channels {
            return Err(format!(
                "{} channel places for {} channels",
                self.places.len(),
                self.channels
            ));
        }
        if self.replica_period == 0 || slots % self.replica_period != 0 {
            return Err(format!(
                "replica period {} does not divide {slots} slots",
                self.replica_period
            ));
        }
        let mut used = vec![vec![false; self.replica_period]; self.cts.len()];
        for c in 0..self.channels {
            for y in 0..self.height {
                for x in 0..self.width {
                    let (ct, s) = self.slot(c, y, x);
                    let cell = used
                        .get_mut(ct)
                        .and_then(|u| u.get_mut(s))
                        .ok_or_else(|| format!("element ({c}, {y}, {x}) at slot {s} of ciphertext {ct} is outside the layout"))?;
                    if *cell {
                        return Err(format!(
                            "element ({c}, {y}, {x}) shares slot {s} of ciphertext {ct}"
                        ));
                    }
                    *cell = true;
                }
            }
        }
        Ok(())
    }

    /// The plan's description of the tensor `name` in this layout: one slot run per (channel, row).
    /// Level and scale are left at 0 for `manage-scales` to fill.
    pub fn signature(&self, name: &str, shape: &[usize]) -> TensorSignature {
        let cts = self
            .cts
            .iter()
            .enumerate()
            .map(|(k, &value)| {
                let mut runs = Vec::new();
                for (c, p) in self.places.iter().enumerate() {
                    if p.ct != k {
                        continue;
                    }
                    for y in 0..self.height {
                        runs.push(SlotRun {
                            slot_start: p.base + y * self.row_step,
                            slot_step: self.col_step,
                            element_start: (c * self.height + y) * self.width,
                            element_step: 1,
                            count: self.width,
                        });
                    }
                }
                PackedCt {
                    value,
                    level: 0,
                    log_scale: 0.0,
                    period: self.replica_period,
                    runs,
                }
            })
            .collect();
        TensorSignature {
            name: name.to_string(),
            shape: shape.to_vec(),
            cts,
        }
    }
}
