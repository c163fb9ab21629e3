//! Per-recording rows and the whole-split summary of `eval --uncertainty`.

use super::calibration::{coverage, verdict, Calibration};
use super::distributions::LEVELS;
use super::frame::Frame;
use super::ranking::*;
use crate::metrics;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One test recording's share of a report: where in a split Σ holds and where it does not.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordingRow {
    pub seq: u32,
    pub frames: usize,
    /// Median translation (m) and rotation (°) error.
    pub median_t: f64,
    pub median_r: f64,
    /// 6-D coverage at 68.3 % and 95.4 %.
    pub coverage: [f64; 2],
}

/// The frames grouped by recording (`seqs[i]` is frame i's), in recording order; regions as in
/// [`coverage`].
pub fn by_recording(frames: &[Frame], seqs: &[u32], dof: Option<f64>) -> Vec<RecordingRow> {
    assert_eq!(
        frames.len(),
        seqs.len(),
        "by_recording: frames and recordings"
    );
    let mut groups: BTreeMap<u32, Vec<&Frame>> = BTreeMap::new();
    for (f, &q) in frames.iter().zip(seqs) {
        groups.entry(q).or_default().push(f);
    }
    groups
        .into_iter()
        .map(|(seq, fr)| {
            let d2: Vec<f64> = fr.iter().map(|f| f.mahalanobis().0).collect();
            let c = coverage(&d2, 6, &[LEVELS[1], LEVELS[3]], dof);
            let mut t: Vec<f64> = fr.iter().map(|f| f.t_err).collect();
            let mut r: Vec<f64> = fr.iter().map(|f| f.r_err).collect();
            RecordingRow {
                seq,
                frames: fr.len(),
                median_t: metrics::median(&mut t),
                median_r: metrics::median(&mut r),
                coverage: [c[0], c[1]],
            }
        })
        .collect()
}

/// The per-recording table of a report.
pub fn recordings_markdown(rows: &[RecordingRow], calibrated: bool) -> String {
    let mut s = format!(
        "Per test recording ({} Σ):\n\n| recording | frames | median t (m) | median r (°) | 6-D at \
         68.3 % | 6-D at 95.4 % |\n|---|---|---|---|---|---|\n",
        if calibrated { "calibrated" } else { "uncalibrated" }
    );
    for r in rows {
        s.push_str(&format!(
            "| seq-{:02} | {} | {:.3} | {:.2} | {} | {} |\n",
            r.seq,
            r.frames,
            r.median_t,
            r.median_r,
            pct(r.coverage[0]),
            pct(r.coverage[1])
        ));
    }
    s.push('\n');
    s
}

/// 90th percentile (nearest rank) of `x`.
pub(crate) fn p90(x: &mut [f64]) -> f64 {
    x.sort_by(f64::total_cmp);
    x[((0.9 * x.len() as f64).ceil() as usize).clamp(1, x.len()) - 1]
}

fn pct(v: f64) -> String {
    format!("{:.1} %", 100.0 * v)
}

/// Everything `eval --uncertainty` measures on one group of test frames (a scene, or all);
/// written to `RUN/uncertainty.json` for `report`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub title: String,
    pub frames: usize,
    pub levels: Vec<f64>,
    /// Coverage of the 6-D, ρ and φ regions, before calibration.
    pub coverage: [Vec<f64>; 3],
    /// The same with the stored calibration applied.
    pub coverage_calibrated: Option<[Vec<f64>; 3]>,
    /// Degrees of freedom of the calibrated regions (Student-t); None: Gaussian (χ²).
    #[serde(default)]
    pub calibrated_dof: Option<f64>,
    pub spearman_t: f64,
    pub spearman_r: f64,
    pub kept: Vec<f64>,
    /// Sparsification by √tr Σ_ρρ (m) and its oracle.
    pub sparse_t: (Vec<f64>, Vec<f64>),
    /// Sparsification by √tr Σ_φφ (°) and its oracle.
    pub sparse_r: (Vec<f64>, Vec<f64>),
    pub ause_t: f64,
    pub ause_r: f64,
    /// Constant mean-pose predictor's median errors (m, °) on the same frames.
    pub constant: (f64, f64),
    /// Reference ranking: Spearman between each frame's distance to its nearest training frame
    /// ([`crate::baseline::novelty`], from the true pose) and its translation / rotation error.
    #[serde(default)]
    pub novelty_spearman: Option<(f64, f64)>,
    /// 95 % intervals of `spearman_t` and `spearman_r` ([`spearman_interval`]).
    #[serde(default)]
    pub spearman_interval: Option<[(f64, f64); 2]>,
    /// When Σ includes the `FeatureNovelty` term (then the fields above are of that
    /// predictive Σ): Spearman of the network's Σ alone, t and r, and their 95 % intervals.
    #[serde(default)]
    pub spearman_network: Option<(f64, f64)>,
    #[serde(default)]
    pub spearman_network_interval: Option<[(f64, f64); 2]>,
    /// 95 % intervals of the calibrated 6-D coverage at each level ([`coverage_intervals`]).
    #[serde(default)]
    pub coverage_calibrated_interval: Option<Vec<(f64, f64)>>,
    /// Diagnostic, from these test frames' own errors (so never a calibration): the per-block
    /// scales ρ, φ a maximum-likelihood fit on them would choose, and the 6-D coverage at each
    /// level under those. Beside the calibrated column it splits a miss into what the held-out
    /// frames' scales get wrong on this split and what no scale per block can fix (Σ's shape).
    #[serde(default)]
    pub test_fitted: Option<((f64, f64), Vec<f64>)>,
}

/// Coverage of the 6-D, ρ and φ regions. A block of a multivariate t is a t with the same
/// degrees of freedom, so the blocks take the same `dof`.
fn coverages(fr: &[Frame], dof: Option<f64>) -> [Vec<f64>; 3] {
    let m: Vec<_> = fr.iter().map(Frame::mahalanobis).collect();
    let col = |k: usize| -> Vec<f64> { m.iter().map(|v| [v.0, v.1, v.2][k]).collect() };
    [
        coverage(&col(0), 6, &LEVELS, dof),
        coverage(&col(1), 3, &LEVELS, dof),
        coverage(&col(2), 3, &LEVELS, dof),
    ]
}

impl Summary {
    pub fn of(
        title: &str,
        frames: &[Frame],
        calibrated: Option<&[Frame]>,
        constant: (f64, f64),
        novelty: Option<&[f64]>,
        network: Option<&[Frame]>,
        dof: Option<f64>,
    ) -> Summary {
        let network = network.filter(|n| n.len() == frames.len());
        let net_spread: Option<(Vec<f64>, Vec<f64>)> =
            network.map(|n| n.iter().map(Frame::spread).unzip());
        let (st, sr): (Vec<f64>, Vec<f64>) = frames.iter().map(Frame::spread).unzip();
        let te: Vec<f64> = frames.iter().map(|f| f.t_err).collect();
        let re: Vec<f64> = frames.iter().map(|f| f.r_err).collect();
        let sparse_t = sparsification(&st, &te, &KEPT);
        let sparse_r = sparsification(&sr, &re, &KEPT);
        Summary {
            title: title.to_string(),
            frames: frames.len(),
            levels: LEVELS.to_vec(),
            coverage: coverages(frames, None),
            coverage_calibrated: calibrated
                .filter(|c| c.len() == frames.len())
                .map(|c| coverages(c, dof)),
            calibrated_dof: calibrated.and(dof),
            coverage_calibrated_interval: calibrated
                .filter(|c| c.len() == frames.len())
                .map(|c| coverage_intervals(c, &LEVELS, dof)),
            test_fitted: calibrated
                .filter(|c| c.len() == frames.len())
                .and_then(|_| Calibration::fit_with(frames, dof).ok())
                .map(|c| {
                    let fitted: Vec<Frame> = frames.iter().map(|f| c.apply_frame(f)).collect();
                    let [six, _, _] = coverages(&fitted, dof);
                    ((c.scale_rho, c.scale_phi), six)
                }),
            spearman_t: spearman(&st, &te),
            spearman_r: spearman(&sr, &re),
            kept: KEPT.to_vec(),
            ause_t: ause(&sparse_t.0, &sparse_t.1, &KEPT),
            ause_r: ause(&sparse_r.0, &sparse_r.1, &KEPT),
            sparse_t,
            sparse_r,
            constant,
            spearman_interval: Some([
                spearman_interval(&st, &te, BOOT_BLOCK, BOOT_DRAWS, 1),
                spearman_interval(&sr, &re, BOOT_BLOCK, BOOT_DRAWS, 2),
            ]),
            novelty_spearman: novelty
                .filter(|n| n.len() == frames.len() && n.iter().all(|v| v.is_finite()))
                .map(|n| (spearman(n, &te), spearman(n, &re))),
            spearman_network: net_spread
                .as_ref()
                .map(|(a, b)| (spearman(a, &te), spearman(b, &re))),
            spearman_network_interval: net_spread.as_ref().map(|(a, b)| {
                [
                    spearman_interval(a, &te, BOOT_BLOCK, BOOT_DRAWS, 1),
                    spearman_interval(b, &re, BOOT_BLOCK, BOOT_DRAWS, 2),
                ]
            }),
        }
    }

    /// The Markdown section: calibration table, Spearman, sparsification with AUSE.
    pub fn markdown(&self) -> String {
        let n = self.frames;
        let mut s = format!("#### {}: {n} test frames\n\n", self.title);
        s.push_str(&self.coverage_table());
        s.push_str(&self.coverage_notes());
        s.push_str(&self.spearman_paragraphs());
        s.push_str(&self.sparsification_table());
        s
    }

    /// The coverage table: each level's share of frames inside its region, before and (when
    /// stored) after calibration, and each column's verdict.
    fn coverage_table(&self) -> String {
        let n = self.frames;
        let mut s = String::new();
        let cal = self.coverage_calibrated.is_some();
        s.push_str("| nominal p | 6-D (χ²₆) | ρ block (χ²₃) | φ block (χ²₃) |");
        if cal {
            match self.calibrated_dof {
                Some(nu) => s.push_str(&format!(
                    " 6-D calibrated (t, {nu} dof) | ρ calibrated (t) | φ calibrated (t) |"
                )),
                None => s.push_str(" 6-D calibrated | ρ calibrated | φ calibrated |"),
            }
        }
        s.push('\n');
        s.push_str(if cal {
            "|---|---|---|---|---|---|---|\n"
        } else {
            "|---|---|---|---|\n"
        });
        let cols: Vec<&Vec<f64>> = self
            .coverage
            .iter()
            .chain(self.coverage_calibrated.iter().flatten())
            .collect();
        for (i, &p) in self.levels.iter().enumerate() {
            s.push_str(&format!("| {} |", pct(p)));
            for c in &cols {
                s.push_str(&format!(" {} |", pct(c[i])));
            }
            s.push('\n');
        }
        s.push_str("| verdict |");
        for c in &cols {
            s.push_str(&format!(" {} |", verdict(c, &self.levels, n)));
        }
        s.push_str("\n\n");
        s
    }

    /// The calibrated coverage's intervals and the test-fitted diagnostic, when present.
    fn coverage_notes(&self) -> String {
        let mut s = String::new();
        if let Some(iv) = &self.coverage_calibrated_interval {
            let parts: Vec<String> = self
                .levels
                .iter()
                .zip(iv)
                .map(|(&p, &(lo, hi))| format!("{}: [{}, {}]", pct(p), pct(lo), pct(hi)))
                .collect();
            s.push_str(&format!(
                "95 % intervals of the calibrated 6-D coverage (block bootstrap as below): {}.\n\n",
                parts.join(", ")
            ));
        }
        if let Some(((a, b), six)) = &self.test_fitted {
            let parts: Vec<String> = self
                .levels
                .iter()
                .zip(six)
                .map(|(&p, &c)| format!("{}: {}", pct(p), pct(c)))
                .collect();
            s.push_str(&format!(
                "Diagnostic, from these test frames' own errors (not a calibration): scaled as a \
                 maximum-likelihood fit on them would choose{} (Σ_ρρ × {a:.3}, Σ_φφ × {b:.3}), the \
                 6-D coverage would be {}. What the calibrated column misses beyond this, the \
                 held-out frames' scales got wrong for this split; what this misses, no scale per \
                 block can fix.\n\n",
                match self.calibrated_dof {
                    Some(nu) => format!(" under the same Student-t ({nu} dof)"),
                    None => String::new(),
                },
                parts.join(", ")
            ));
        }
        s
    }

    /// Spearman of spread against error, with its intervals, the network's Σ alone and the
    /// true-pose reference when present.
    fn spearman_paragraphs(&self) -> String {
        let mut s = String::new();
        let which = if self.spearman_network.is_some() {
            "predictive Σ (made as said above: novelty terms added, or the image-novelty Σ)"
        } else {
            "network's own Σ"
        };
        s.push_str(&format!(
            "Spearman ρ ({which}, before calibration): √tr Σ_ρρ vs translation error \
             **{:.3}**, √tr Σ_φφ vs rotation error **{:.3}**.\n\n",
            self.spearman_t, self.spearman_r
        ));
        if let Some([(tl, th), (rl, rh)]) = self.spearman_interval {
            s.push_str(&format!(
                "95 % intervals (block bootstrap over the test frames in recording order, blocks \
                 of {BOOT_BLOCK} frames, {BOOT_DRAWS} draws): translation [{tl:.3}, {th:.3}], \
                 rotation [{rl:.3}, {rh:.3}].\n\n"
            ));
        }
        if let Some((nt, nr)) = self.spearman_network {
            s.push_str(&format!(
                "The network's Σ alone: translation **{nt:.3}**, rotation **{nr:.3}**"
            ));
            if let Some([(tl, th), (rl, rh)]) = self.spearman_network_interval {
                s.push_str(&format!(
                    " (95 % intervals [{tl:.3}, {th:.3}] and [{rl:.3}, {rh:.3}])"
                ));
            }
            s.push_str(".\n\n");
        }
        if let Some((nt, nr)) = self.novelty_spearman {
            s.push_str(&format!(
                "Reference, from the true pose (no image predictor sees it): each frame's distance to \
                 its nearest training frame (m and ° over the constant predictor's median errors) vs \
                 translation error {nt:.3}, vs rotation error {nr:.3}.\n\n"
            ));
        }
        s
    }

    /// Sparsification: median and oracle errors of the most certain frames, AUSE and the
    /// constant predictor.
    fn sparsification_table(&self) -> String {
        let mut s = String::new();
        s.push_str(
            "| most certain | median t (m) | oracle t (m) | median r (°) | oracle r (°) |\n",
        );
        s.push_str("|---|---|---|---|---|\n");
        for i in 0..self.kept.len() {
            s.push_str(&format!(
                "| {:.0} % | {:.3} | {:.3} | {:.2} | {:.2} |\n",
                100.0 * self.kept[i],
                self.sparse_t.0[i],
                self.sparse_t.1[i],
                self.sparse_r.0[i],
                self.sparse_r.1[i]
            ));
        }
        s.push_str(&format!(
            "| AUSE | {:.3} m | | {:.2}° | |\n| constant mean-pose predictor (all frames) | {:.3} | | \
             {:.2} | |\n\n",
            self.ause_t, self.ause_r, self.constant.0, self.constant.1
        ));
        s
    }
}
