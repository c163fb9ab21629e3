//! The epoch loop: train from the current position to `cfg.epochs`, evaluating and
//! checkpointing after each epoch and, per [`super::RunOptions`], inside epochs.

use super::error::{Result, RunError};
use super::guard::{self, EpochProgress};
use super::metrics_file::EpochMetrics;
use super::trainer::Trainer;
use crate::optim::StepLr;
use indicatif::ProgressBar;
use std::time::Instant;

impl Trainer {
    /// Trains from the current epoch (or the mid-epoch position of the checkpoint resumed from)
    /// to `cfg.epochs`, calling `on_epoch` after each. Checkpoints after every epoch and, per
    /// `RunOptions`, inside epochs; stops on a non-finite loss or gradient unless told to skip.
    pub fn run(&mut self, progress: bool, mut on_epoch: impl FnMut(&EpochMetrics)) -> Result<()> {
        std::fs::create_dir_all(&self.cfg.out).map_err(|source| RunError::File {
            path: self.cfg.out.clone(),
            action: "cannot create the run folder",
            source,
        })?;
        let sched = StepLr {
            step_size: self.cfg.lr_step,
            gamma: self.cfg.lr_gamma,
        };
        // A kill between the checkpoint and the metrics files leaves the metrics one epoch
        // behind; the history in the checkpoint is the truth, so write it out again.
        if !self.history.is_empty() {
            self.write_metrics()?;
        }
        let mut last_save = Instant::now();
        while self.epoch < self.cfg.epochs {
            let e = self.epoch;
            let lr = sched.lr(self.cfg.lr, e);
            let mut prog = self.resume_position(e)?;
            let waited0 = self.comm.wait_seconds();
            let bar = self.progress_bar(progress, e, &prog);
            let secs = self.train_steps(e, lr, &mut prog, &bar, &mut last_save)?;
            bar.finish_and_clear();
            let m = self.end_epoch(&prog, secs, waited0)?;
            last_save = Instant::now();
            on_epoch(&m);
        }
        Ok(())
    }

    /// Where epoch `e` starts: its first batch, or the mid-epoch checkpoint's position when it
    /// was written for this epoch's shuffle.
    fn resume_position(&mut self, e: usize) -> Result<EpochProgress> {
        let nb = self.train.num_batches();
        let order = self.train.order(e);
        Ok(match self.progress.take() {
            None => EpochProgress::start(e, &order),
            Some(p) => {
                if p.order_fingerprint != guard::fingerprint(&order) || p.step > nb {
                    return Err(RunError::ShuffleChanged {
                        out: self.cfg.out.clone(),
                        step: p.step,
                        epoch: e + 1,
                    });
                }
                p
            }
        })
    }

    /// Epoch `e`'s progress bar, on rank 0 when asked for (a hidden one otherwise), starting at
    /// the images already trained.
    fn progress_bar(&self, progress: bool, e: usize, prog: &EpochProgress) -> ProgressBar {
        if progress && self.comm.is_root() {
            let b = ProgressBar::new(self.train.len() as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "epoch {prefix} [{bar:30}] {pos}/{len} img  {per_sec}  ETA {eta}  {msg}",
                )
                .expect("template")
                .progress_chars("=> "),
            );
            b.set_prefix(format!("{}/{}", e + 1, self.cfg.epochs));
            b.set_position((prog.step * self.cfg.batch).min(self.train.len()) as u64);
            b.reset_eta();
            b
        } else {
            ProgressBar::hidden()
        }
    }

    /// Epoch `e`'s remaining training steps from `prog.step`, checkpointing inside the epoch
    /// when due; returns the epoch's training seconds (including those before a resume).
    fn train_steps(
        &mut self,
        e: usize,
        lr: f64,
        prog: &mut EpochProgress,
        bar: &ProgressBar,
        last_save: &mut Instant,
    ) -> Result<f64> {
        let nb = self.train.num_batches();
        let root = self.comm.is_root();
        let t0 = Instant::now();
        let secs_before = prog.seconds;
        let mut iter = self.train.epoch_from(e, prog.step);
        for bi in prog.step..nb {
            let b = iter.next().ok_or(RunError::LoaderEndedEarly)??;
            // Images of the global batch (every rank's shard).
            let n = b.global_n;
            let frames = b.indices.clone();
            let seed =
                self.cfg.seed ^ ((e as u64) << 32) ^ bi as u64 ^ ((self.comm.rank() as u64) << 56);
            guard::trace(|| format!("step {} {}", e + 1, bi + 1));
            match self.step(b, lr, seed) {
                Ok(l) => prog.add_loss(l, n),
                Err(err) => {
                    let at = format!("epoch {}, step {} of {nb}", e + 1, bi + 1);
                    self.skip_or_stop(err, &at, &frames, bar)?;
                    prog.skipped += 1;
                }
            }
            prog.step = bi + 1;
            bar.inc(n as u64);
            bar.set_message(format!(
                "loss {:.4}",
                prog.loss_sum() / prog.images.max(1) as f64
            ));
            let due = match self.options.checkpoint_every {
                Some(0) => false,
                Some(k) => prog.step.is_multiple_of(k),
                None => last_save.elapsed().as_secs_f64() >= 60.0 * self.options.checkpoint_minutes,
            };
            if due && prog.step < nb {
                prog.seconds = secs_before + t0.elapsed().as_secs_f64();
                if root {
                    self.save_checkpoint(Some(prog))?;
                }
                *last_save = Instant::now();
            }
        }
        drop(iter);
        Ok(secs_before + t0.elapsed().as_secs_f64())
    }

    /// A failed step at `at`: other errors end the run; a non-finite loss or gradient ends it
    /// too unless `--skip-nonfinite`, which warns (the caller counts the skipped batch).
    fn skip_or_stop(
        &self,
        err: RunError,
        at: &str,
        frames: &[usize],
        bar: &ProgressBar,
    ) -> Result<()> {
        let RunError::NonFinite(nf) = err else {
            return Err(err);
        };
        let names = self.frame_names(frames);
        if !self.options.skip_nonfinite {
            return Err(RunError::Diverged {
                at: at.to_string(),
                what: nf,
                out: self.cfg.out.clone(),
                frames: names,
            });
        }
        bar.suspend(|| eprintln!("warning: {at}: {nf}; batch skipped ({names})"));
        Ok(())
    }

    /// The end of an epoch of `secs` training seconds: rank 0's communication wait (since
    /// `waited0`), the evaluation, the epoch's metrics in the history, the ranks' weights
    /// compared, and (rank 0) the checkpoint and metrics files.
    fn end_epoch(&mut self, prog: &EpochProgress, secs: f64, waited0: f64) -> Result<EpochMetrics> {
        let root = self.comm.is_root();
        if self.comm.size() > 1 && root {
            let w = self.comm.wait_seconds() - waited0;
            eprintln!(
                "rank 0 of {}: {w:.2} s of {secs:.2} s training waiting on communication ({:.1}%)",
                self.comm.size(),
                100.0 * w / secs
            );
        }
        guard::trace(|| format!("eval begin {}", self.epoch + 1));
        let (mt, mr, scenes) = self.evaluate()?;
        guard::trace(|| format!("eval end {}", self.epoch + 1));
        self.epoch += 1;
        let m = EpochMetrics {
            epoch: self.epoch,
            train_loss: prog.loss_sum() / prog.images.max(1) as f64,
            median_t_m: mt,
            median_r_deg: mr,
            scenes,
            epoch_seconds: secs,
            train_img_per_s: prog.images as f64 / secs,
            skipped_batches: prog.skipped,
        };
        self.history.push(m.clone());
        if self.comm.size() > 1 {
            self.check_same_weights(&format!("after epoch {}", self.epoch))?;
        }
        if root {
            // Checkpoint first: it holds the history, so the metrics can always be rebuilt.
            self.save_checkpoint(None)?;
            self.write_metrics()?;
        }
        Ok(m)
    }

    /// The image files of a batch, for messages (the first 16, then a count).
    fn frame_names(&self, indices: &[usize]) -> String {
        let s = self.train.samples();
        let mut names: Vec<String> = indices
            .iter()
            .take(16)
            .map(|&i| s[i].image.display().to_string())
            .collect();
        if indices.len() > 16 {
            names.push(format!("… ({} frames in all)", indices.len()));
        }
        names.join(", ")
    }
}
