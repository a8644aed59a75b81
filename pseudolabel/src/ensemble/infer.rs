//! Inference: a batch through every member (side by side or in turn), each member's output put
//! on anyd's axes and branches, then the ensemble statistics.

use std::path::Path;

use ort::session::Session;
use ort::value::TensorRef;

use super::{member_statistics, Ensemble, FrameStats, Member};
use crate::convention::WAYPOINTS;
use crate::interface::Interface;
use crate::model::ModelError;

/// One frame, preprocessed, as fed to the ensemble.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInput {
    /// `3·H·W` floats, CHW, RGB in [0, 1] ([`model_input`](crate::model_input)); an `[interface]`'s
    /// channel order and scaling are applied when the members run.
    pub pixels: Vec<f32>,
    /// Ego speed, m/s.
    pub speed: f32,
    /// The model's region input: [`Ensemble::region_inputs`] of the frame's region.
    pub region: i64,
}

impl Ensemble {
    /// Runs every member on the frames and returns the ensemble statistics per frame.
    pub fn predict(&self, frames: &[FrameInput]) -> Result<Vec<FrameStats>, ModelError> {
        let per = self.spec.pixels_per_frame();
        let mut pixels = Vec::with_capacity(per * frames.len());
        for (i, f) in frames.iter().enumerate() {
            if f.pixels.len() != per {
                return Err(ModelError::Input(format!(
                    "frame {i} has {} pixel values, the model needs 3x{}x{} = {per}",
                    f.pixels.len(),
                    self.spec.input_size.0,
                    self.spec.input_size.1
                )));
            }
            pixels.extend_from_slice(&f.pixels);
        }
        let speed: Vec<f32> = frames.iter().map(|f| f.speed).collect();
        let region: Vec<i64> = frames.iter().map(|f| f.region).collect();
        self.predict_batch(&pixels, &speed, &region)
    }

    /// [`Ensemble::predict`] on a contiguous batch: `pixels` is `N·3·H·W`, `speed` and `region` are `N`.
    pub fn predict_batch(
        &self,
        pixels: &[f32],
        speed: &[f32],
        region: &[i64],
    ) -> Result<Vec<FrameStats>, ModelError> {
        let outputs = self.member_outputs(pixels, speed, region)?;
        Ok(member_statistics(&outputs, speed.len()))
    }

    /// Each member's raw waypoints for a batch, `[members][N·3·5·2]` (branches left, forward, right).
    pub fn member_outputs(
        &self,
        pixels: &[f32],
        speed: &[f32],
        region: &[i64],
    ) -> Result<Vec<Vec<f32>>, ModelError> {
        let n = speed.len();
        let (h, w) = self.spec.input_size;
        if region.len() != n || pixels.len() != n * 3 * h * w {
            return Err(ModelError::Input(format!(
                "batch of {n} speeds has {} regions and {} pixel values (expected {n} and {})",
                region.len(),
                pixels.len(),
                n * 3 * h * w
            )));
        }
        let g = self.region_bound;
        if let Some((i, r)) = region
            .iter()
            .enumerate()
            .find(|(_, r)| !(0..g).contains(*r))
        {
            return Err(ModelError::Input(format!(
                "frame {i}: region input {r} is outside the models' range (0..{g})"
            )));
        }
        if let Some((i, s)) = speed.iter().enumerate().find(|(_, s)| !s.is_finite()) {
            return Err(ModelError::Input(format!(
                "frame {i}: speed {s} is not a finite number"
            )));
        }
        if n == 0 {
            return Ok(vec![Vec::new(); self.members.len()]);
        }
        // The interface's channel order and scaling, once for every member.
        let fed = self.interface.feed_pixels(pixels, h * w);
        let batch = Batch {
            pixels: &fed,
            speed,
            region,
            n,
        };
        if !self.options.sequential_members {
            // One scoped thread per member (the calling thread takes the last): a thread start costs
            // microseconds, a batch tens of milliseconds, so a persistent pool would buy nothing.
            std::thread::scope(|scope| {
                let (last, rest) = self.members.split_last().expect("at least two members");
                let handles: Vec<_> = rest
                    .iter()
                    .map(|m| scope.spawn(move || self.member_output(m, &batch)))
                    .collect();
                let last = self.member_output(last, &batch);
                let mut out: Vec<Result<Vec<f32>, ModelError>> = handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                    .collect();
                out.push(last);
                out.into_iter().collect()
            })
        } else {
            self.members
                .iter()
                .map(|m| self.member_output(m, &batch))
                .collect()
        }
    }

    /// One member's waypoints for a checked batch, `N·3·5·2`, in metres on anyd's axes.
    fn member_output(&self, member: &Member, batch: &Batch<'_>) -> Result<Vec<f32>, ModelError> {
        let n = batch.n;
        let per_branch = WAYPOINTS * 2;
        let iface = &self.interface;
        let mut session = member.session.lock().unwrap_or_else(|p| p.into_inner());
        let mut flat = vec![0f32; n * 3 * per_branch];
        // Three-branch models ignore the command; one-branch models run once per command.
        let commands: &[usize] = if self.spec.branches == 3 {
            &[1]
        } else {
            &[0, 1, 2]
        };
        for &c in commands {
            let mut command = vec![0f32; n * 3];
            for row in command.chunks_mut(3) {
                row[iface.command_position(c)] = 1.0;
            }
            let values = self.run_pieces(&mut session, member, batch, &command)?;
            let expect = n * per_branch * self.spec.branches;
            if values.len() != expect {
                return Err(ModelError::Run {
                    path: member.path.clone(),
                    message: format!(
                        "returned {} waypoint values, expected {expect}",
                        values.len()
                    ),
                });
            }
            for i in 0..n {
                // anyd's branch b (left, forward, right) is the model's branch in command order.
                let branches: Vec<(usize, usize)> = if self.spec.branches == 3 {
                    (0..3)
                        .map(|b| (b, i * 3 + iface.command_position(b)))
                        .collect()
                } else {
                    vec![(c, i)]
                };
                for (b, src) in branches {
                    let dst = (i * 3 + b) * per_branch;
                    flat[dst..dst + per_branch]
                        .copy_from_slice(&values[src * per_branch..(src + 1) * per_branch]);
                }
            }
        }
        if !iface.is_anyd_output() {
            for p in flat.chunks_exact_mut(2) {
                let m = iface.to_metres([p[0], p[1]]);
                p.copy_from_slice(&m);
            }
        }
        Ok(flat)
    }

    /// Runs a member on the batch, in pieces of its fixed batch size if it has one (the last piece
    /// padded with copies of its last frame, whose outputs are dropped).
    fn run_pieces(
        &self,
        session: &mut Session,
        member: &Member,
        batch: &Batch<'_>,
        command: &[f32],
    ) -> Result<Vec<f32>, ModelError> {
        let (h, w) = self.spec.input_size;
        let per = 3 * h * w;
        let Some(size) = member.fixed_batch.filter(|&b| b != batch.n) else {
            return run_member(
                session,
                &member.path,
                &self.interface,
                batch,
                command,
                (h, w),
                self.has_command_input,
            );
        };
        let mut out = Vec::new();
        for start in (0..batch.n).step_by(size) {
            let end = (start + size).min(batch.n);
            let pad = |values: &[f32], width: usize| {
                let mut v = values[start * width..end * width].to_vec();
                let last = v[v.len() - width..].to_vec();
                for _ in end - start..size {
                    v.extend_from_slice(&last);
                }
                v
            };
            let (pixels, speed, region, command) = (
                pad(batch.pixels, per),
                pad(batch.speed, 1),
                batch.region[start..end]
                    .iter()
                    .copied()
                    .chain(std::iter::repeat_n(
                        batch.region[end - 1],
                        size - (end - start),
                    ))
                    .collect::<Vec<i64>>(),
                pad(command, 3),
            );
            let piece = Batch {
                pixels: &pixels,
                speed: &speed,
                region: &region,
                n: size,
            };
            let values = run_member(
                session,
                &member.path,
                &self.interface,
                &piece,
                &command,
                (h, w),
                self.has_command_input,
            )?;
            let per_frame = values.len() / size;
            out.extend_from_slice(&values[..(end - start) * per_frame]);
        }
        Ok(out)
    }
}

/// A validated batch, borrowed by every member.
#[derive(Clone, Copy)]
struct Batch<'a> {
    pixels: &'a [f32],
    speed: &'a [f32],
    region: &'a [i64],
    n: usize,
}

fn run_member(
    session: &mut Session,
    path: &Path,
    iface: &Interface,
    batch: &Batch<'_>,
    command: &[f32],
    (h, w): (usize, usize),
    with_command: bool,
) -> Result<Vec<f32>, ModelError> {
    let run_err = |e: ort::Error| ModelError::Run {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let n = batch.n;
    let image = TensorRef::from_array_view(([n, 3, h, w], batch.pixels)).map_err(run_err)?;
    let speed = TensorRef::from_array_view(([n], batch.speed)).map_err(run_err)?;
    let region = TensorRef::from_array_view(([n], batch.region)).map_err(run_err)?;
    let mut inputs = ort::inputs! {
        iface.image.as_str() => image,
        iface.speed.as_str() => speed,
        iface.region.as_str() => region,
    };
    if with_command {
        let command = TensorRef::from_array_view(([n, 3], command)).map_err(run_err)?;
        inputs.push((iface.command.as_str().into(), command.into()));
    }
    let outputs = session.run(inputs).map_err(run_err)?;
    let (_, values) = outputs[iface.output.as_str()]
        .try_extract_tensor::<f32>()
        .map_err(run_err)?;
    Ok(values.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{EnsembleOptions, GraphOptimization};
    use std::path::PathBuf;

    fn fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/ensemble.toml")
    }

    #[test]
    fn every_setting_computes_the_same_waypoints() {
        if crate::init_runtime().is_err() {
            eprintln!("skipped: ONNX Runtime is not installed (scripts/setup.sh)");
            return;
        }
        let reference = Ensemble::open(&[fixture()], &EnsembleOptions::ort_defaults()).unwrap();
        let per = reference.spec().pixels_per_frame();
        let g = reference.spec().vocabulary.len() as i64;
        let n = 7;
        let pixels: Vec<f32> = (0..n * per).map(|i| (i % 251) as f32 / 250.0).collect();
        let speed: Vec<f32> = (0..n).map(|i| i as f32 * 1.5).collect();
        let region: Vec<i64> = (0..n as i64).map(|i| i % g).collect();
        let want = reference.member_outputs(&pixels, &speed, &region).unwrap();
        for options in [
            EnsembleOptions::default(),
            EnsembleOptions {
                ort_threads: Some(2),
                ..EnsembleOptions::default()
            },
            EnsembleOptions {
                graph_optimization: GraphOptimization::Disable,
                ..EnsembleOptions::default()
            },
        ] {
            let e = Ensemble::open(&[fixture()], &options).unwrap();
            assert_eq!(e.options(), &options);
            let got = e.member_outputs(&pixels, &speed, &region).unwrap();
            assert_eq!(got.len(), want.len(), "{options:?}");
            // Members keep their order, and their numbers up to float reassociation.
            for (g, w) in got.iter().zip(&want) {
                let diff = g
                    .iter()
                    .zip(w)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(diff <= 1e-5, "{}: differs by {diff}", options.describe());
            }
        }
    }

    #[test]
    fn a_bad_batch_is_refused_with_parallel_members() {
        if crate::init_runtime().is_err() {
            return;
        }
        let e = Ensemble::from_toml(&fixture()).unwrap();
        assert!(!e.options().sequential_members);
        let per = e.spec().pixels_per_frame();
        let err = e
            .member_outputs(&vec![0.5; 2 * per], &[1.0, f32::NAN], &[0, 0])
            .unwrap_err();
        assert!(err.to_string().contains("frame 1"), "{err}");
    }
}
