//! The folded projection fitted for one model: exact where the cells are
//! linear in the samples, else fitted on sample pixels and kept where it
//! checks out.

use super::*;

/// Sample pixels an encoded fold is fitted on ([`make_fold`]), at most.
pub(super) const FOLD_FIT_PIXELS: usize = 1 << 15;

/// Sample pixels (others) an encoded fold is checked on, at most.
pub(super) const FOLD_CHECK_PIXELS: usize = 1 << 14;

/// Light samples a vector past which no fold is fitted (the fit's normal
/// equations grow as their square, and a fit needs some pixels a sample).
pub(super) const FOLD_MAX_INPUTS: usize = 512;

/// Mixed into the pixel index to split the sample into fit and check
/// pixels independently of the statistics sample's own hash.
pub(super) const FOLD_SALT: u64 = 0x5EED_F01D_0000_0037;

/// How much more squared error a fitted fold may leave than the exact
/// projection on the check pixels (the maps less their reconstruction,
/// summed) where the error at unseen lights is not known: the smoothest
/// pixels are folded up to this, the rest projected exactly.
pub const FOLD_TOLERANCE: f64 = 0.01;

/// The share of the expected error at unseen lights
/// ([`CompressOptions::expected_mse`]) a fitted fold may add, measured as
/// the change of the relit values (in the same units) on the check pixels
/// (0.5 %: 0.02 dB if the errors add). Measured held out on the RTI
/// protocol's domes (bench/rti-protocol.sh's relief, tabletop and noisy
/// tabletop, and the shared POV-Ray dome; encoded interpolation, chosen by
/// cross-validation): folding every pixel cost 0.09–0.75 dB (the check's
/// estimate of the added error was 2–8 % of the expected, the rest the
/// chooser's P moving); 2 % folded 30–100 % of the pixels and cost 0.09
/// and 0.11 dB where P stayed, 0.5–0.75 dB where P moved; 0.5 % folds 50 %
/// and 17 % of the relief's and POV-Ray dome's pixels at −0.01 dB and
/// none of the tabletops' (under a tenth of the pixels: too few to pay for the split).
pub const FOLD_SHARE: f64 = 0.005;

/// A fold serves at least one pixel in this many of the check's, or the
/// maps of every pixel are projected (a chunk split between the two costs
/// copies).
pub(super) const FOLD_LEAST_SHARE: usize = 10;

/// The units of [`CompressOptions::expected_mse`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Units {
    /// Linear values.
    Linear,
    /// 8-bit codes of linear values.
    Linear8,
    /// 8-bit sRGB codes.
    Srgb8,
}

impl Units {
    /// A relit linear value in these units.
    pub(super) fn of(self, v: f32) -> f64 {
        match self {
            Units::Linear => v as f64,
            Units::Linear8 => 255.0 * v.clamp(0.0, 1.0) as f64,
            Units::Srgb8 => 255.0 * crate::color::linear_to_srgb(v.clamp(0.0, 1.0)) as f64,
        }
    }
}

/// Sample pixels a fold is fitted and checked on: a band of them, their
/// pixel indices in the image (for the split) and their projector slots.
pub(super) struct FoldSource<'a> {
    pub(super) band: &'a Band,
    pub(super) global: Vec<usize>,
    pub(super) slots: Vec<u32>,
}

/// `f(slot, rows, out)` for each slot's vectors (`slots[r]` vector r's),
/// P results a vector, gathered back in vector order.
pub(super) fn by_slot(
    slots: &[u32],
    p: usize,
    mut f: impl FnMut(usize, &[u32], &mut [f32]),
) -> Vec<f32> {
    let mut order: Vec<usize> = (0..slots.len()).collect();
    order.sort_by_key(|&r| slots[r]);
    let mut out = vec![0.0f32; slots.len() * p];
    let (mut rows, mut tmp) = (Vec::new(), Vec::new());
    for group in order.chunk_by(|&a, &b| slots[a] == slots[b]) {
        rows.clear();
        rows.extend(group.iter().map(|&r| r as u32));
        tmp.resize(rows.len() * p, 0.0);
        f(slots[group[0]] as usize, &rows, &mut tmp);
        for (&r, k) in group.iter().zip(tmp.chunks_exact(p)) {
            out[r * p..(r + 1) * p].copy_from_slice(k);
        }
    }
    out
}

/// Pass 2's folded projections ([`crate::precompute::fold`]) of unaligned
/// `projectors` (and of `assignment`'s features): exact folds where the
/// cells are linear in the samples; for encoded interpolation, folds fitted
/// on some of `source`'s pixels and, checked on others (clusters assigned
/// as pass 2 would), kept for the smoothest pixels (least
/// [`folding::roughness`]), as many as keep the relit values' change within
/// [`FOLD_SHARE`] of `expected` (the error at unseen lights, and its units)
/// or, without it, the maps' squared error within [`FOLD_TOLERANCE`] of
/// the exact projection's. `None`: project every pixel's maps.
#[allow(clippy::too_many_arguments)]
pub(super) fn make_fold(
    sampling: &CellSampling,
    directions: &[[f64; 3]],
    expected: Option<(f64, Units)>,
    color: ColorBasis,
    p: usize,
    projectors: &[Projector],
    assignment: Option<&ClusterAssignment>,
    source: Option<FoldSource>,
) -> Option<FoldedJob> {
    let planes = color.planes();
    // As many lights as cells (a light on every cell centre): a pixel's
    // samples are as many values as its map, and folding saves nothing.
    if sampling.lights >= sampling.cells() {
        return None;
    }
    let w = folding::interpolation_matrix(sampling);
    if folding::is_linear(sampling) {
        return Some(FoldedJob {
            projectors: projectors
                .par_iter()
                .map(|pr| Folded::linear(&pr.matrix, &pr.mean, &w, planes))
                .collect(),
            features: assignment
                .map(|a| Folded::linear(&a.features.matrix, &a.features.mean, &w, planes)),
            limit: f32::INFINITY,
            pairs: Vec::new(),
        });
    }
    let source = source?;
    if planes * sampling.lights > FOLD_MAX_INPUTS {
        return None;
    }
    let (fit_px, check_px) = fit_and_check_pixels(&source.global)?;
    let fit = FoldFit {
        sampling,
        expected,
        sets: color.sets(),
        planes,
        p,
        nd: assignment.map_or(0, |a| a.features.matrix.len() / a.features.mean.len()),
        projectors,
        assignment,
        source,
        pairs: folding::light_pairs(directions),
        w,
        means: projectors
            .iter()
            .map(|pr| folding::projected_mean(&pr.matrix, &pr.mean))
            .collect(),
    };
    let (fitted, fitted_features) = fit.fit(&fit_px);
    let checked: Vec<(f32, f64, f64)> = check_px
        .par_chunks(CHUNK)
        .flat_map_iter(|chunk| fit.check(chunk, &fitted, fitted_features.as_ref()))
        .collect();
    let limit = fold_limit(checked, expected, sampling.cells())?;
    Some(FoldedJob {
        projectors: fitted,
        features: fitted_features,
        limit,
        pairs: fit.pairs,
    })
}

/// The source's pixels (by their image index `global`) a fold is fitted on
/// and those it is checked on: disjoint deterministic random subsets of
/// at most [`FOLD_FIT_PIXELS`] and [`FOLD_CHECK_PIXELS`]; `None` if either
/// is empty.
fn fit_and_check_pixels(global: &[usize]) -> Option<(Vec<usize>, Vec<usize>)> {
    let n = global.len();
    let rf = (FOLD_FIT_PIXELS as f64 / n.max(1) as f64).min(0.5);
    let rc = (FOLD_CHECK_PIXELS as f64 / n.max(1) as f64).min(0.5);
    let (mut fit_px, mut check_px) = (Vec::new(), Vec::new());
    for (j, &g) in global.iter().enumerate() {
        let u = (crate::input::dataset::splitmix64(g as u64 ^ FOLD_SALT) >> 11) as f64
            / (1u64 << 53) as f64;
        if u < rf {
            fit_px.push(j);
        } else if u < rf + rc {
            check_px.push(j);
        }
    }
    (!fit_px.is_empty() && !check_px.is_empty()).then_some((fit_px, check_px))
}

/// The roughness below which pixels are folded: the smoothest, as many as
/// keep the fold's added error (`checked`: per check pixel its roughness,
/// the exact projection's error and the fold's) within the allowance;
/// `None` when that is under one pixel in [`FOLD_LEAST_SHARE`].
fn fold_limit(
    mut checked: Vec<(f32, f64, f64)>,
    expected: Option<(f64, Units)>,
    cells: usize,
) -> Option<f32> {
    let e_exact: f64 = checked.iter().map(|c| c.1).sum();
    let allowed = match expected {
        // Every relit value of the check pixels (3 planes of N cells).
        Some((mse, _)) => FOLD_SHARE * mse * (checked.len() * 3 * cells) as f64,
        None => FOLD_TOLERANCE * e_exact,
    };
    checked.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut added, mut folded, mut limit) = (0.0f64, 0usize, f32::NEG_INFINITY);
    // (The added error is not monotone in the roughness: the longest
    // prefix within the allowance.)
    for (i, &(r, e, f)) in checked.iter().enumerate() {
        added += f - e;
        if added <= allowed {
            (folded, limit) = (i + 1, r);
        }
    }
    (folded * FOLD_LEAST_SHARE >= checked.len()).then_some(limit)
}

/// An encoded fold's fit and check ([`make_fold`]'s arguments and what
/// follows from them).
struct FoldFit<'a> {
    sampling: &'a CellSampling,
    expected: Option<(f64, Units)>,
    sets: usize,
    planes: usize,
    p: usize,
    /// The clustering's features a pixel (0 without an assignment).
    nd: usize,
    projectors: &'a [Projector],
    assignment: Option<&'a ClusterAssignment>,
    source: FoldSource<'a>,
    pairs: Vec<(u32, u32)>,
    /// The interpolation matrix.
    w: DMatrix<f64>,
    /// Each projector's Φμ.
    means: Vec<Vec<f32>>,
}

impl FoldFit<'_> {
    fn packed(&self, t: usize) -> &PackedComponents {
        self.projectors[t].packed().expect("unaligned projectors")
    }

    /// A chunk of the source's pixels: sample vectors, maps' vectors, the
    /// vectors' slots, the pixels' roughness.
    fn pieces(&self, chunk: &[usize]) -> (Vec<f32>, Vec<f32>, Vec<u32>, Vec<f32>) {
        let band = self.source.band.pick_pixels(chunk.iter().copied());
        let cnt = chunk.len();
        let (mut s, mut mt, mut x) = (Vec::new(), Vec::new(), Vec::new());
        folding::append_sample_vectors(&band, 0, cnt, false, &mut s);
        let per_px = s.len() / cnt.max(1);
        let rough: Vec<f32> = s
            .chunks_exact(per_px.max(1))
            .map(|e| folding::roughness(e, &self.pairs))
            .collect();
        if self.sampling.space == InterpolationSpace::Encoded {
            crate::color::decode_extended_in_place(&mut s);
        }
        chunk_maps(self.sampling, &band, 0, cnt, &mut mt);
        chunk_vectors(&mt, 3 * cnt, &mut x);
        let slots: Vec<u32> = chunk
            .iter()
            .flat_map(|&j| std::iter::repeat_n(self.source.slots[j], self.sets))
            .collect();
        (s, x, slots, rough)
    }

    /// The folds fitted on `fit_px`: every vector's Φv for its own basis
    /// (and the features' basis) from its samples.
    fn fit(&self, fit_px: &[usize]) -> (Vec<Folded>, Option<Folded>) {
        let (p, nd) = (self.p, self.nd);
        // Per chunk: samples, Φv of the own basis, Φv of the features', slots.
        type Part = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<u32>);
        let parts: Vec<Part> = fit_px
            .par_chunks(CHUNK)
            .map(|chunk| {
                let (s, x, slots, _) = self.pieces(chunk);
                let y = by_slot(&slots, p, |t, rows, out| {
                    project_rows(self.packed(t), &x, rows, out)
                });
                let mut yf = vec![0.0f32; slots.len() * nd];
                if let Some(a) = self.assignment {
                    let rows = all_rows(slots.len());
                    project_rows(a.features.packed().expect("unaligned"), &x, &rows, &mut yf);
                }
                (s, y, yf, slots)
            })
            .collect();
        let mut s_all = Vec::new();
        let mut y_all = Vec::new();
        let mut yf_all = Vec::new();
        let mut slots_all = Vec::new();
        for (s, y, yf, slots) in parts {
            s_all.extend_from_slice(&s);
            y_all.extend_from_slice(&y);
            yf_all.extend_from_slice(&yf);
            slots_all.extend_from_slice(&slots);
        }
        let targets: Vec<folding::Target> = self
            .projectors
            .iter()
            .map(|pr| folding::Target {
                matrix: &pr.matrix,
                mean: &pr.mean,
            })
            .collect();
        let (w, planes) = (&self.w, self.planes);
        let fitted = folding::fit(&targets, w, planes, &s_all, &y_all, &slots_all, p);
        let fitted_features = self.assignment.map(|a| {
            let zeros = vec![0u32; slots_all.len()];
            let target = folding::Target {
                matrix: &a.features.matrix,
                mean: &a.features.mean,
            };
            folding::fit(&[target], w, planes, &s_all, &yf_all, &zeros, nd)
                .pop()
                .expect("one target")
        });
        (fitted, fitted_features)
    }

    /// Per pixel of a chunk of check pixels: its roughness, and the exact
    /// projection's error and the fold's (or, where the error at unseen
    /// lights is known, 0 and the change of the relit values in its units).
    fn check(
        &self,
        chunk: &[usize],
        fitted: &[Folded],
        fitted_features: Option<&Folded>,
    ) -> Vec<(f32, f64, f64)> {
        let (p, sets) = (self.p, self.sets);
        let (s, x, slots, rough) = self.pieces(chunk);
        let exact = |slots: &[u32]| {
            by_slot(slots, p, |t, rows, out| {
                project_rows(self.packed(t), &x, rows, out);
                for k in out.chunks_exact_mut(p) {
                    k.iter_mut().zip(&self.means[t]).for_each(|(k, &m)| *k -= m);
                }
            })
        };
        let folded_slots: Vec<u32> = match (self.assignment, fitted_features) {
            (Some(a), Some(ff)) => {
                let mut feat = vec![0.0f32; slots.len() * self.nd];
                ff.project(&s, &all_rows(slots.len()), &mut feat);
                crate::precompute::cluster::assign(&feat, a.km.dim, &a.km.centres)
                    .into_iter()
                    .flat_map(|c| std::iter::repeat_n(c as u32, sets))
                    .collect()
            }
            _ => slots.clone(),
        };
        let kappa = by_slot(&folded_slots, p, |t, rows, out| {
            fitted[t].project(&s, rows, out)
        });
        let k_exact = exact(&slots);
        let k_there = if folded_slots == slots {
            k_exact.clone()
        } else {
            exact(&folded_slots)
        };
        let d = x.len() / slots.len().max(1);
        let residual = |r: usize, t: usize, k: &[f32]| -> f64 {
            let v = &x[r * d..(r + 1) * d];
            let mean = &self.projectors[t].mean;
            let total: f64 = v
                .iter()
                .zip(mean)
                .map(|(&a, &m)| (a as f64 - m as f64).powi(2))
                .sum();
            total - k.iter().map(|&c| (c as f64).powi(2)).sum::<f64>()
        };
        let (mut a, mut b) = (vec![0.0f32; d], vec![0.0f32; d]);
        (0..chunk.len())
            .map(|j| {
                let (mut e_exact, mut e_fold) = (0.0f64, 0.0f64);
                for r in j * sets..(j + 1) * sets {
                    let (t, u) = (slots[r] as usize, folded_slots[r] as usize);
                    let (k, there) = (&kappa[r * p..(r + 1) * p], &k_there[r * p..(r + 1) * p]);
                    if let Some((_, units)) = self.expected {
                        self.rebuild(t, &k_exact[r * p..(r + 1) * p], &mut a);
                        self.rebuild(u, k, &mut b);
                        e_fold += a
                            .iter()
                            .zip(&b)
                            .map(|(&x, &y)| (units.of(x) - units.of(y)).powi(2))
                            .sum::<f64>();
                        continue;
                    }
                    e_exact += residual(r, t, &k_exact[r * p..(r + 1) * p]);
                    let off: f64 = k
                        .iter()
                        .zip(there)
                        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                        .sum();
                    e_fold += residual(r, u, there) + off;
                }
                (rough[j], e_exact, e_fold)
            })
            .collect()
    }

    /// The map (D values, into `out`) a vector's coefficients `k` of
    /// projector `t` give.
    fn rebuild(&self, t: usize, k: &[f32], out: &mut [f32]) {
        let pr = &self.projectors[t];
        let d = pr.mean.len();
        out.copy_from_slice(&pr.mean);
        for (&c, row) in k.iter().zip(pr.matrix.chunks_exact(d)) {
            out.iter_mut().zip(row).for_each(|(r, &b)| *r += c * b);
        }
    }
}

/// The row numbers 0 .. `count`.
fn all_rows(count: usize) -> Vec<u32> {
    (0..count as u32).collect()
}
