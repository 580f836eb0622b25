//! The slot table: a model's eigencomponents and mean rotated to every
//! (cluster, angle bin) pair its pixels use.
//!
//! Eigen-numbers χ(k, θ, c) = Σ_cells φ(k, θ)·Lmap_c need the k-th component
//! rotated to angle bin θ; a clustered model (Sloan et al. 2003) has a basis
//! and mean per cluster. A *slot* is a distinct (cluster, angle bin) pair in
//! use, numbered in ascending order of cluster, then bin. Both the relighter
//! ([`crate::synthesis::relight::Relighter`]) and the web viewer's export
//! ([`crate::web`], whose `rotated.bin` is this table and whose `bins.bin`
//! is [`RotatedComponents::pixel_slot`]) read this one table, so a slot means
//! the same in both.

use crate::model::Model;
use crate::model::rotation::{AngleBins, RotationTable};
use crate::{Error, Result};
use rayon::prelude::*;

/// The eigencomponents and mean rotated to every (cluster, angle bin) pair
/// a model's pixels use.
#[derive(Debug, Clone, PartialEq)]
pub struct RotatedComponents {
    /// Cells N.
    pub cells: usize,
    /// Components P.
    pub components: usize,
    /// Colour planes of a component: 1 (per-channel), or 3 (joint colour).
    pub planes: usize,
    /// Each slot's angle bin. Slots are the (cluster, bin) pairs in use,
    /// ascending by cluster then bin (for an unclustered model: the bins in
    /// use, ascending).
    pub bins_used: Vec<u16>,
    /// Per slot, its cluster (all 0 for unclustered models).
    pub slot_cluster: Vec<u16>,
    /// Per pixel, its slot.
    pub pixel_slot: Vec<u16>,
    /// `[slot][P + 1][planes · N]`: the P rotated components, then the
    /// rotated mean (zero for an uncentred model); each plane a row of N.
    pub data: Vec<f32>,
}

/// Most (cluster, angle bin) pairs a model may use: slots are `u16`.
pub const MAX_SLOTS: usize = u16::MAX as usize;

impl RotatedComponents {
    /// Rotates `model`'s components and mean, plane by plane, to each
    /// (cluster, angle bin) pair its pixels use.
    pub fn new(model: &Model) -> Result<Self> {
        let grid = model.grid()?;
        let n = grid.len();
        let p = model.info.components;
        let planes = model.info.color.planes();
        let d = planes * n;
        let kc = model.clusters();
        if model.basis.len() != kc * p * d || model.mean.as_ref().is_some_and(|m| m.len() != kc * d)
        {
            return Err(Error::Invalid(format!(
                "the model's basis holds {} values, not K·P·{planes}·N = {}",
                model.basis.len(),
                kc * p * d
            )));
        }
        // The maps read in place (a pixel's key made as needed): at 80 Mpx
        // copies and a key a pixel would be 1 GB beside the model.
        let pixels = model.info.width * model.info.height;
        let (bins, clusters) = (&model.angle_bins, &model.cluster);
        for (what, map) in [("angle bins", bins), ("cluster ids", clusters)] {
            if !map.is_empty() && map.len() != pixels {
                return Err(Error::Invalid(format!(
                    "the model holds {} {what} for {pixels} pixels",
                    map.len()
                )));
            }
        }
        let nbins = model.info.angle_bins.max(1);
        let at = |map: &[u16], i: usize| map.get(i).copied().unwrap_or(0) as usize;
        let key = |i: usize| at(clusters, i) * nbins + at(bins, i);
        if let Some(i) = (0..pixels).find(|&i| at(bins, i) >= nbins || at(clusters, i) >= kc) {
            return Err(Error::Invalid(format!(
                "a pixel has angle bin {} and cluster {}, the model only {nbins} bins and {kc} \
                 clusters",
                at(bins, i),
                at(clusters, i)
            )));
        }
        let (used, pixel_slot) = slots(pixels, key, kc * nbins)?;
        let aligned = !model.angle_bins.is_empty();
        let rotations = RotationTable::new(&grid, AngleBins(nbins));
        let mean = model.mean.clone().unwrap_or_else(|| vec![0.0; kc * d]);
        let mut data = vec![0.0f32; used.len() * (p + 1) * d];
        data.par_chunks_mut((p + 1) * d)
            .zip(&used)
            .for_each(|(out, &key)| {
                let (c, b) = (key / nbins, key % nbins);
                let basis = &model.basis[c * p * d..(c + 1) * p * d];
                // Every plane of a component (and of the mean) is a row of N.
                let src_rows = basis
                    .chunks_exact(n)
                    .chain(mean[c * d..(c + 1) * d].chunks_exact(n));
                for (src, dst) in src_rows.zip(out.chunks_exact_mut(n)) {
                    if aligned {
                        rotations.forward(b).apply(src, dst);
                    } else {
                        dst.copy_from_slice(src);
                    }
                }
            });
        Ok(RotatedComponents {
            cells: n,
            components: p,
            planes,
            bins_used: used.iter().map(|&k| (k % nbins) as u16).collect(),
            slot_cluster: used.iter().map(|&k| (k / nbins) as u16).collect(),
            pixel_slot,
            data,
        })
    }

    /// Slots in the table.
    pub fn slots(&self) -> usize {
        self.bins_used.len()
    }

    /// The rotated component `k` (k = P: the mean) of slot `slot`, all its
    /// planes (`planes · N` values).
    pub fn component(&self, slot: usize, k: usize) -> &[f32] {
        let (d, p) = (self.planes * self.cells, self.components);
        let at = (slot * (p + 1) + k) * d;
        &self.data[at..at + d]
    }

    /// The plane that colour channel `c` (0, 1, 2) of component `k` (k = P:
    /// the mean) meets the light with: plane `c`, or the one grey plane of a
    /// per-channel model.
    pub fn plane(&self, slot: usize, k: usize, c: usize) -> &[f32] {
        let n = self.cells;
        let at = if self.planes == 1 { 0 } else { c * n };
        &self.component(slot, k)[at..at + n]
    }
}

/// The distinct keys `key(i)` of `count` pixels (each below `range`)
/// ascending, and each pixel's index among them: a table when `range` is
/// small, else a sorted list.
fn slots(
    count: usize,
    key: impl Fn(usize) -> usize,
    range: usize,
) -> Result<(Vec<usize>, Vec<u16>)> {
    let too_many = |count: usize| {
        Error::Invalid(format!(
            "the model uses {count} (cluster, angle bin) pairs, more than {MAX_SLOTS}: \
             compress with fewer clusters or angle bins"
        ))
    };
    if range <= 1 << 20 {
        let mut table = vec![u16::MAX; range];
        for i in 0..count {
            table[key(i)] = 0;
        }
        let mut used = Vec::new();
        for (k, t) in table.iter_mut().enumerate() {
            if *t == 0 {
                if used.len() >= MAX_SLOTS {
                    return Err(too_many(used.len() + 1));
                }
                *t = used.len() as u16;
                used.push(k);
            }
        }
        Ok((used, (0..count).map(|i| table[key(i)]).collect()))
    } else {
        let mut used: Vec<usize> = (0..count).map(&key).collect();
        used.par_sort_unstable();
        used.dedup();
        if used.len() > MAX_SLOTS {
            return Err(too_many(used.len()));
        }
        let slot = |k: usize| used.binary_search(&k).expect("a key in use") as u16;
        let pixel_slot = (0..count).map(|i| slot(key(i))).collect();
        Ok((used, pixel_slot))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_the_keys_in_use_ascending() {
        let keys = [7, 3, 7, 0, 3, 12];
        for range in [13, (1 << 20) + 1] {
            let (used, px) = slots(keys.len(), |i| keys[i], range).unwrap();
            assert_eq!(used, vec![0, 3, 7, 12]);
            assert_eq!(px, vec![2, 1, 2, 0, 1, 3]);
        }
    }
}
