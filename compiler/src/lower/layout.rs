//! Where a tensor's elements live in ciphertext slots (the contract between the lowerings).
//!
//! A tensor [C, H, W] (a flat vector is C = H = 1) may span several ciphertexts. Channel c sits in
//! ciphertext `cts[places[c].ct]`; its element (y, x) at slot `places[c].base + y * row_step + x *
//! col_step`. Gapped layouts (steps larger than the dense ones) are what a strided convolution
//! produces for free, and other channels may be multiplexed into the gaps. When `replica_period` is
//! smaller than the slot count, the whole pattern repeats every `replica_period` slots (the encryptor
//! replicates inputs so), which lets one rotation serve every replica.

use fhec_ir::plan::{CtId, PackedCt, SlotRun, TensorSignature};

use super::builder::Packed;
use super::conv::ConvGeometry;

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
        if self.replica_period == 0 || !slots.is_multiple_of(self.replica_period) {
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

    /// Contiguous channels-first packing of a [C, H, W] tensor (channel c at c*H*W, rows of W slots),
    /// as many whole channels per ciphertext as fit; each ciphertext's block of `pow2(channels * H *
    /// W)` slots is replicated across it. `cts` are filled in by the caller (placeholders here).
    pub fn contiguous(
        channels: usize,
        height: usize,
        width: usize,
        slots: usize,
    ) -> Result<Self, String> {
        let plane = (height * width).max(1);
        let per_ct = (slots / plane).min(channels.max(1));
        if per_ct == 0 {
            return Err(format!(
                "one channel of {height} x {width} = {plane} values exceeds the {slots} slots of a ciphertext"
            ));
        }
        let n_cts = channels.div_ceil(per_ct).max(1);
        let places = (0..channels)
            .map(|c| ChannelPlace {
                ct: c / per_ct,
                base: (c % per_ct) * plane,
            })
            .collect();
        Ok(Self {
            cts: vec![CtId(u32::MAX); n_cts],
            channels,
            height,
            width,
            row_step: width.max(1),
            col_step: 1,
            places,
            replica_period: (per_ct * plane).next_power_of_two().min(slots),
        })
    }

    /// Slots from a channel's first element to its last, plus one.
    pub fn span(&self) -> usize {
        self.height.saturating_sub(1) * self.row_step
            + self.width.saturating_sub(1) * self.col_step
            + 1
    }

    /// (index into `cts`, slot) of flat element e = (c * H + y) * W + x.
    pub fn element_slot(&self, e: usize) -> (usize, usize) {
        let w = self.width.max(1);
        let h = self.height.max(1);
        self.slot(e / (w * h), (e / w) % h, e % w)
    }

    /// The single-ciphertext flat view (element e at slot e), if this layout is one.
    pub fn as_packed(&self) -> Option<Packed> {
        let plane = self.height * self.width;
        let contiguous = self.cts.len() == 1
            && (self.col_step == 1 || self.width <= 1)
            && (self.row_step == self.width || self.height <= 1)
            && self
                .places
                .iter()
                .enumerate()
                .all(|(c, p)| p.ct == 0 && p.base == c * plane);
        contiguous.then(|| Packed {
            ct: self.cts[0],
            period: self.replica_period,
            numel: self.numel(),
        })
    }

    /// The same slots read as a [C, H, W] tensor of the same size: itself when the grid matches, a
    /// contiguous reinterpretation of a flat layout, else None (the elements are not on such a grid).
    pub fn as_grid(&self, channels: usize, height: usize, width: usize) -> Option<Self> {
        if (self.channels, self.height, self.width) == (channels, height, width) {
            return Some(self.clone());
        }
        if channels * height * width != self.numel() {
            return None;
        }
        let p = self.as_packed()?;
        let plane = height * width;
        Some(Self {
            cts: vec![p.ct],
            channels,
            height,
            width,
            row_step: width.max(1),
            col_step: 1,
            places: (0..channels)
                .map(|c| ChannelPlace {
                    ct: 0,
                    base: c * plane,
                })
                .collect(),
            replica_period: p.period,
        })
    }

    /// The smallest power-of-two block (at most the replica period) that holds every channel's grid
    /// without crossing a block boundary.
    pub fn block_size(&self) -> usize {
        let mut block = self.span().next_power_of_two();
        while block < self.replica_period {
            let fits = self
                .places
                .iter()
                .all(|p| p.base / block == (p.base + self.span() - 1) / block);
            if fits {
                return block;
            }
            block *= 2;
        }
        self.replica_period
    }

    /// Where a convolution over this layout puts its output (`cts` are placeholders for the caller to
    /// fill): the output grid is this grid subsampled by the stride (row step `s_h * row_step`, column
    /// step `s_w * col_step`), so every kernel tap is one rotation for all output positions. Output
    /// channels are multiplexed into "lanes", the sub-grid offsets the stride leaves free around each
    /// input lane (checked against collisions), then into blocks of the input's block size, then into
    /// ciphertexts. Err says why no placement exists.
    pub fn conv_output(&self, g: &ConvGeometry, slots: usize) -> Result<Self, String> {
        let (oh, ow) = (g.out_h(), g.out_w());
        let rs = g.stride[0] * self.row_step;
        let cs = g.stride[1] * self.col_step;
        let out_span = oh.saturating_sub(1) * rs + ow.saturating_sub(1) * cs + 1;
        let mut block = self.block_size();
        let mut base_lanes: Vec<usize> = self.places.iter().map(|p| p.base % block).collect();
        if out_span > block {
            block = out_span.next_power_of_two();
            base_lanes = vec![0];
        }
        if block > slots {
            return Err(format!(
                "one output channel spans {out_span} slots (rows of {oh} x {ow} at steps {rs}, {cs}), more than the {slots} slots of a ciphertext"
            ));
        }
        base_lanes.sort_unstable();
        base_lanes.dedup();
        let mut candidates: Vec<usize> = base_lanes
            .iter()
            .flat_map(|&l| {
                (0..g.stride[0]).flat_map(move |oy| {
                    (0..g.stride[1]).map(move |ox| l + oy * self.row_step + ox * self.col_step)
                })
            })
            .collect();
        candidates.sort_unstable();
        candidates.dedup();
        let mut used = vec![false; block];
        let mut lanes = Vec::new();
        for l in candidates {
            if lanes.len() == g.out_c {
                break;
            }
            let cells: Option<Vec<usize>> = (0..oh)
                .flat_map(|y| (0..ow).map(move |x| l + y * rs + x * cs))
                .map(|s| (s < block && !used[s]).then_some(s))
                .collect();
            if let Some(cells) = cells {
                for s in cells {
                    used[s] = true;
                }
                lanes.push(l);
            }
        }
        if lanes.is_empty() {
            lanes.push(0);
        }
        let blocks_per_ct = slots / block;
        let places: Vec<ChannelPlace> = (0..g.out_c)
            .map(|co| {
                let blk = co / lanes.len();
                ChannelPlace {
                    ct: blk / blocks_per_ct,
                    base: (blk % blocks_per_ct) * block + lanes[co % lanes.len()],
                }
            })
            .collect();
        let n_cts = places.iter().map(|p| p.ct + 1).max().unwrap_or(1);
        // One ciphertext: the output repeats with the input's period (each diagonal is periodic in it),
        // or with the power of two holding its blocks if that is longer. This keeps a following Dense
        // short (fewer folds, shorter diagonals).
        let blocks = g.out_c.div_ceil(lanes.len());
        let replica_period = if n_cts == 1 {
            self.replica_period
                .max((blocks * block).next_power_of_two())
                .min(slots)
        } else {
            slots
        };
        let layout = Self {
            cts: vec![CtId(u32::MAX); n_cts],
            channels: g.out_c,
            height: oh,
            width: ow,
            row_step: rs,
            col_step: cs,
            places,
            replica_period,
        };
        layout.validate(slots)?;
        Ok(layout)
    }

    /// The slot runs of ciphertext `k` (one per channel row), in element order.
    pub fn runs_of(&self, k: usize) -> Vec<SlotRun> {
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
        runs
    }

    /// The same layout over other ciphertexts (one per ciphertext of this one).
    pub fn with_cts(&self, cts: Vec<CtId>) -> Self {
        Self {
            cts,
            ..self.clone()
        }
    }

    /// The plan's description of the tensor `name` in this layout: one slot run per (channel, row).
    /// Level and scale are left at 0 for `manage-scales` to fill.
    pub fn signature(&self, name: &str, shape: &[usize]) -> TensorSignature {
        let cts = self
            .cts
            .iter()
            .enumerate()
            .map(|(k, &value)| {
                let runs = self.runs_of(k);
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
