//! Recorded episodes played back as PPO's environments play theirs: B
//! slots each run whole episodes back to back, L steps per segment, so the
//! recurrent state can carry from one segment to the next and the policy
//! learns from the state it has at step 100 of an episode, not only from a
//! fresh one.

use anyhow::{bail, Result};
use dataset::reader::{DatasetReader, WindowConfig, Windows};
use std::collections::VecDeque;

/// One recorded step.
pub(super) struct Step {
    pub rgb: Vec<u8>,
    pub gps: [f32; 2],
    /// The ObjectNav target category (None in PointNav).
    pub target: Option<u8>,
    pub action: u8,
    pub oracle: u8,
    pub delta: [f32; 3],
    pub drift: (f32, f32),
    pub reward: f32,
    /// The discounted return from this step to the episode's end,
    /// `Σ γ^k r_{t+k}` (the value head's target).
    pub ret: f32,
}

/// Whole episodes of a dataset, frames decoded, in a seeded order (the
/// reader's shard order), pass after pass.
pub(super) struct EpisodeStream<'a> {
    reader: &'a DatasetReader,
    seed: u64,
    pass: u64,
    steps: Windows,
    /// The first step of the next episode, read ahead.
    ahead: Option<(u64, Step)>,
    /// Episodes given in this pass.
    in_pass: usize,
    gamma: f32,
}

impl<'a> EpisodeStream<'a> {
    pub fn new(reader: &'a DatasetReader, seed: u64, gamma: f32) -> Result<Self> {
        Ok(EpisodeStream {
            reader,
            seed,
            pass: 0,
            steps: Self::open(reader, seed, 0)?,
            ahead: None,
            in_pass: 0,
            gamma,
        })
    }

    /// Windows of one step from a one-episode buffer: the steps of each
    /// episode in order, episode after episode.
    fn open(reader: &DatasetReader, seed: u64, pass: u64) -> Result<Windows> {
        reader.windows(&WindowConfig {
            len: 1,
            batch: 1,
            seed: seed ^ (pass << 20),
            shuffle_buffer: 1,
            decode_rgb: true,
            decode_depth: false,
            decode_semantic: false,
            read_free_space: false,
        })
    }

    fn next_step(&mut self) -> Result<Option<(u64, Step)>> {
        let Some(w) = self.steps.next() else {
            return Ok(None);
        };
        let w = w?;
        let rgb = w
            .rgb
            .ok_or_else(|| anyhow::anyhow!("steps were read without frames"))?;
        Ok(Some((
            w.episode_id[0],
            Step {
                rgb,
                gps: w.gps[0],
                target: w.target[0],
                action: w.actions[0],
                oracle: w.oracle_actions[0],
                delta: w.delta[0],
                drift: (w.drift_m[0], w.drift_r[0]),
                reward: w.reward[0],
                ret: 0.0,
            },
        )))
    }

    pub fn next_episode(&mut self) -> Result<Vec<Step>> {
        let first = match self.ahead.take() {
            Some(s) => s,
            None => match self.next_step()? {
                Some(s) => s,
                None => {
                    if self.in_pass == 0 {
                        bail!(
                            "{}: the dataset holds no episode",
                            self.reader.dir().display()
                        );
                    }
                    self.pass += 1;
                    self.in_pass = 0;
                    self.steps = Self::open(self.reader, self.seed, self.pass)?;
                    return self.next_episode();
                }
            },
        };
        let id = first.0;
        let mut ep = vec![first.1];
        while let Some((i, s)) = self.next_step()? {
            if i != id {
                self.ahead = Some((i, s));
                break;
            }
            ep.push(s);
        }
        let mut g = 0f32;
        for s in ep.iter_mut().rev() {
            g = s.reward + self.gamma * g;
            s.ret = g;
        }
        self.in_pass += 1;
        Ok(ep)
    }
}

/// The episodes of several datasets (the oracle's and DAgger rounds'),
/// mixed by a `Mixer`, so the mix replays the same on a resume. One
/// dataset is its `EpisodeStream` as it is.
pub(super) struct MixedStream<'a> {
    streams: Vec<EpisodeStream<'a>>,
    mixer: Option<Mixer>,
}

impl<'a> MixedStream<'a> {
    pub fn new(readers: &'a [DatasetReader], seed: u64, gamma: f32) -> Result<Self> {
        let streams = readers
            .iter()
            .enumerate()
            .map(|(i, r)| EpisodeStream::new(r, seed.wrapping_add(i as u64), gamma))
            .collect::<Result<Vec<_>>>()?;
        let mixer = if readers.len() > 1 {
            let sizes: Vec<u64> = readers
                .iter()
                .map(|r| r.manifest().total_episodes)
                .collect();
            Some(Mixer::new(&sizes, seed)?)
        } else {
            None
        };
        Ok(MixedStream { streams, mixer })
    }

    pub fn next_episode(&mut self) -> Result<Vec<Step>> {
        let i = self.mixer.as_mut().map_or(0, Mixer::next);
        self.streams[i].next_episode()
    }
}

/// Which dataset the next episode comes from: dataset i with probability
/// proportional to its episode count, drawn by a seeded generator.
pub(super) struct Mixer {
    weights: rand::distr::weighted::WeightedIndex<u64>,
    rng: rand_chacha::ChaCha8Rng,
}

impl Mixer {
    pub fn new(sizes: &[u64], seed: u64) -> Result<Mixer> {
        use rand::SeedableRng;
        Ok(Mixer {
            weights: rand::distr::weighted::WeightedIndex::new(sizes).map_err(|e| {
                anyhow::anyhow!("the training datasets hold no episode to mix ({e})")
            })?,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6D69_7865),
        })
    }

    pub fn next(&mut self) -> usize {
        use rand::distr::Distribution;
        self.weights.sample(&mut self.rng)
    }
}

/// B slots of episodes being played back.
pub(super) struct Slots {
    queues: Vec<VecDeque<Step>>,
    /// Δs of the slot's previous step in its episode (odometry), if any.
    prev: Vec<Option<[f32; 3]>>,
}

/// One segment, time-major (entry `t·B + b`).
pub(super) struct Segment {
    pub steps: Vec<Step>,
    /// 1 where an episode starts (the state is reset before the step).
    pub starts: Vec<f32>,
    /// The previous step's Δs, zeros at an episode's start.
    pub odometry: Vec<[f32; 3]>,
    pub b: usize,
    pub l: usize,
}

impl Slots {
    pub fn new(b: usize) -> Slots {
        Slots {
            queues: (0..b).map(|_| VecDeque::new()).collect(),
            prev: vec![None; b],
        }
    }

    /// The next `l` steps of every slot; a slot whose episode ends takes
    /// the stream's next one.
    pub fn segment(&mut self, stream: &mut MixedStream, l: usize) -> Result<Segment> {
        let b = self.queues.len();
        let mut seg = Segment {
            steps: Vec::with_capacity(l * b),
            starts: Vec::with_capacity(l * b),
            odometry: Vec::with_capacity(l * b),
            b,
            l,
        };
        for _ in 0..l {
            for k in 0..b {
                if self.queues[k].is_empty() {
                    self.queues[k] = stream.next_episode()?.into();
                    self.prev[k] = None;
                }
                let step = self.queues[k]
                    .pop_front()
                    .expect("a fresh episode has steps");
                seg.starts
                    .push(if self.prev[k].is_none() { 1.0 } else { 0.0 });
                seg.odometry.push(self.prev[k].unwrap_or([0.0; 3]));
                self.prev[k] = Some(step.delta);
                seg.steps.push(step);
            }
        }
        Ok(seg)
    }
}

#[cfg(test)]
mod tests {
    use super::Mixer;

    #[test]
    fn the_mix_follows_the_datasets_sizes_and_replays_from_its_seed() {
        let mut m = Mixer::new(&[300, 100, 0], 9).unwrap();
        let picks: Vec<usize> = (0..4000).map(|_| m.next()).collect();
        let share = picks.iter().filter(|&&i| i == 1).count() as f64 / 4000.0;
        assert!((share - 0.25).abs() < 0.03, "{share}");
        assert!(!picks.contains(&2), "an empty dataset was drawn");
        let mut again = Mixer::new(&[300, 100, 0], 9).unwrap();
        assert!(picks.iter().all(|&p| p == again.next()));
        assert!(Mixer::new(&[0, 0], 9).is_err());
    }
}
