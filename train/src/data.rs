//! Demonstration datasets in the format of docs/formats.md ("Dataset files"), cut into training
//! samples: (state, task, chunk of the next T actions, padded at the end of an episode by repeating the
//! last action, as the reference's `pad_seq_length` does).

use nina_runtime::io::TensorFile;
use serde_json::Value;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    File(#[from] nina_runtime::NinaError),
    #[error("{file}: {reason}")]
    Invalid { file: String, reason: String },
}

pub struct Episode {
    /// Row range in `states` / `actions`.
    pub start: usize,
    pub end: usize,
    pub task: usize,
    pub held_out: bool,
}

pub struct Dataset {
    pub name: String,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    pub state_dim: usize,
    pub action_dim: usize,
    pub episodes: Vec<Episode>,
    pub tasks: Vec<String>,
    pub multimodal: Vec<String>,
    /// The file's `nina.dataset` metadata.
    pub meta: Value,
}

/// One training sample: a step of an episode.
#[derive(Clone, Copy, Debug)]
pub struct Sample {
    pub episode: usize,
    pub t: usize,
}

impl Dataset {
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let f = TensorFile::open(path)?;
        let label = f.label().to_string();
        let bad = |reason: String| DataError::Invalid {
            file: label.clone(),
            reason,
        };
        let meta: Value = match f.metadata().get("nina.dataset") {
            Some(s) => serde_json::from_str(s)
                .map_err(|e| bad(format!("metadata `nina.dataset` is not JSON: {e}")))?,
            None => {
                return Err(bad(
                    "no `nina.dataset` metadata: not a nina dataset file".into()
                ))
            }
        };
        let shape2 = |name: &str| -> Result<[usize; 2], DataError> {
            match f.shape(name) {
                Some(s) if s.len() == 2 => Ok([s[0], s[1]]),
                Some(s) => Err(bad(format!(
                    "tensor `{name}` has shape {s:?}, expected [N, dim]"
                ))),
                None => Err(DataError::File(nina_runtime::NinaError::MissingTensor {
                    file: label.clone(),
                    name: name.into(),
                })),
            }
        };
        let [n, sd] = shape2("states")?;
        let [na, ad] = shape2("actions")?;
        if na != n {
            return Err(bad(format!("`states` has {n} rows but `actions` has {na}")));
        }
        let states = f.f32("states", &[n, sd])?;
        let actions = f.f32("actions", &[n, ad])?;
        if let Some(i) = actions.iter().position(|a| a.abs() > 1.0 + 1e-6) {
            return Err(bad(format!(
                "`actions` must lie in [-1, 1]; row {} has {}",
                i / ad,
                actions[i]
            )));
        }
        let e = f
            .shape("episode_task")
            .map(|s| s[0])
            .ok_or_else(|| bad("missing tensor `episode_task`".into()))?;
        let offsets = f.i64("episode_offsets", &[e + 1])?;
        let task = f.i64("episode_task", &[e])?;
        let split = f.i64("episode_split", &[e])?;
        if offsets[0] != 0 || offsets[e] as usize != n {
            return Err(bad(format!(
                "`episode_offsets` must run from 0 to {n}, got {}..{}",
                offsets[0], offsets[e]
            )));
        }
        let tasks: Vec<String> = meta["tasks"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|v| v.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        let mut episodes = Vec::with_capacity(e);
        for i in 0..e {
            let (s0, s1) = (offsets[i], offsets[i + 1]);
            if s1 <= s0 {
                return Err(bad(format!(
                    "episode {i} is empty or offsets decrease ({s0}..{s1})"
                )));
            }
            if task[i] < 0 || (!tasks.is_empty() && task[i] as usize >= tasks.len()) {
                return Err(bad(format!(
                    "episode {i} has task {} outside the {} tasks",
                    task[i],
                    tasks.len()
                )));
            }
            episodes.push(Episode {
                start: s0 as usize,
                end: s1 as usize,
                task: task[i] as usize,
                held_out: split[i] == 1,
            });
        }
        Ok(Dataset {
            name: meta["name"].as_str().unwrap_or("dataset").to_string(),
            states,
            actions,
            state_dim: sd,
            action_dim: ad,
            episodes,
            multimodal: meta["multimodal_tasks"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|v| v.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_default(),
            tasks,
            meta,
        })
    }

    pub fn num_tasks(&self) -> usize {
        self.tasks
            .len()
            .max(self.episodes.iter().map(|e| e.task + 1).max().unwrap_or(1))
    }

    /// Every (episode, step) of the training or the held-out split.
    pub fn samples(&self, held_out: bool) -> Vec<Sample> {
        self.episodes
            .iter()
            .enumerate()
            .filter(|(_, e)| e.held_out == held_out)
            .flat_map(|(i, e)| (0..e.end - e.start).map(move |t| Sample { episode: i, t }))
            .collect()
    }

    pub fn state(&self, s: Sample) -> &[f32] {
        let r = self.episodes[s.episode].start + s.t;
        &self.states[r * self.state_dim..(r + 1) * self.state_dim]
    }

    /// actions[t .. t+T], padded by repeating the episode's last action.
    pub fn chunk(&self, s: Sample, horizon: usize, out: &mut Vec<f32>) {
        let e = &self.episodes[s.episode];
        let d = self.action_dim;
        for k in 0..horizon {
            let r = (e.start + s.t + k).min(e.end - 1);
            out.extend_from_slice(&self.actions[r * d..(r + 1) * d]);
        }
    }

    /// Per-dimension mean and standard deviation of the training states (for the encoder).
    pub fn state_stats(&self) -> (Vec<f32>, Vec<f32>) {
        let sd = self.state_dim;
        let rows: Vec<usize> = self
            .episodes
            .iter()
            .filter(|e| !e.held_out)
            .flat_map(|e| e.start..e.end)
            .collect();
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0.0f64; sd];
        for &r in &rows {
            for j in 0..sd {
                mean[j] += self.states[r * sd + j] as f64 / n;
            }
        }
        let mut var = vec![0.0f64; sd];
        for &r in &rows {
            for j in 0..sd {
                var[j] += (self.states[r * sd + j] as f64 - mean[j]).powi(2) / n;
            }
        }
        (
            mean.iter().map(|&m| m as f32).collect(),
            var.iter().map(|&v| (v.sqrt() as f32).max(1e-3)).collect(),
        )
    }

    /// A numeric metadata field (e.g. LASA's `action_to_state`).
    pub fn meta_f64(&self, key: &str) -> Option<f64> {
        self.meta[key].as_f64()
    }
}

/// A random dataset of the given shapes (for throughput measurements and tests): states N(0, 1),
/// actions uniform in [-1, 1], one task, the last episode held out.
pub fn synthetic(
    state_dim: usize,
    action_dim: usize,
    episode_len: usize,
    episodes: usize,
    seed: u64,
) -> Dataset {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = episode_len * episodes;
    let states = (0..n * state_dim)
        .map(|_| rng.random::<f32>() * 2.0 - 1.0)
        .collect();
    let actions = (0..n * action_dim)
        .map(|_| rng.random::<f32>() * 2.0 - 1.0)
        .collect();
    Dataset {
        name: "synthetic".into(),
        states,
        actions,
        state_dim,
        action_dim,
        episodes: (0..episodes)
            .map(|e| Episode {
                start: e * episode_len,
                end: (e + 1) * episode_len,
                task: 0,
                held_out: e + 1 == episodes,
            })
            .collect(),
        tasks: vec!["synthetic".into()],
        multimodal: Vec::new(),
        meta: serde_json::json!({"name": "synthetic"}),
    }
}
