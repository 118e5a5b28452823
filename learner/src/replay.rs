//! The replay buffer: a fixed-capacity ring of transitions in flat columns, uniform minibatches
//! drawn with the caller's seeded RNG, and an exact save/restore to a safetensors file.
//!
//! Memory is [`BYTES_PER_TRANSITION`] = 86 bytes a row (s and s′ 2 × 9 f32, a 2 f32, r f32, two u8
//! flags): 1 M transitions take 86 MB (82 MiB). The columns are allocated zeroed at full capacity,
//! which the OS backs lazily, so an empty large buffer costs almost nothing until written.
//!
//! # File
//! Tensors `observations` `[len, 9]` f32, `actions` `[len, 2]` f32, `rewards` `[len]` f32,
//! `next_observations` `[len, 9]` f32, `terminals` `[len]` u8, `truncations` `[len]` u8, in storage
//! order (row i is slot i of the ring), and metadata `format` = `gyro-replay`, `format_version`,
//! `capacity`, `position` (the next slot to write), `len`. Restoring gives the same buffer bit for
//! bit, including which rows the next pushes overwrite.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use gyro_sim::{StepBuffers, ACT_DIM, OBS_DIM};
use rand::Rng;

use crate::dataset::Dataset;
use crate::error::{ensure, Context, Result};
use crate::io::{bad_file, f32_view, u8_view, write_safetensors, StFile};
use crate::transitions::{TransitionColumns, TransitionsRef};

/// Bytes one stored transition takes.
pub const BYTES_PER_TRANSITION: usize = (2 * OBS_DIM + ACT_DIM + 1) * 4 + 2;

// The memory budget of spec §5's buffer of 10⁶ transitions: 100 MiB.
const _: () = assert!(1_000_000 * BYTES_PER_TRANSITION <= 100 * 1024 * 1024);

/// Largest capacity accepted (8.6 GB of columns); larger requests and files are errors.
pub const MAX_CAPACITY: usize = 100_000_000;

/// Version of the replay file format.
pub const REPLAY_FORMAT_VERSION: u32 = 1;

/// A minibatch as tensors (f32).
#[derive(Clone, Debug)]
pub struct Batch {
    /// `[B, 9]`
    pub observations: Tensor,
    /// `[B, 2]`
    pub actions: Tensor,
    /// `[B]`
    pub rewards: Tensor,
    /// `[B, 9]`
    pub next_observations: Tensor,
    /// `[B]`, 0.0 or 1.0
    pub terminals: Tensor,
    /// `[B]`, 0.0 or 1.0
    pub truncations: Tensor,
}

impl Batch {
    /// Builds the tensors of a batch from columns.
    pub fn from_columns(t: TransitionsRef<'_>, device: &Device) -> Result<Batch> {
        let b = t.len();
        let flags = |f: &[u8]| {
            Tensor::from_vec(f.iter().map(|&x| x as f32).collect::<Vec<f32>>(), b, device)
        };
        Ok(Batch {
            observations: Tensor::from_slice(t.observations, (b, OBS_DIM), device)
                .ctx("batch observations")?,
            actions: Tensor::from_slice(t.actions, (b, ACT_DIM), device).ctx("batch actions")?,
            rewards: Tensor::from_slice(t.rewards, b, device).ctx("batch rewards")?,
            next_observations: Tensor::from_slice(t.next_observations, (b, OBS_DIM), device)
                .ctx("batch next observations")?,
            terminals: flags(t.terminals).ctx("batch terminals")?,
            truncations: flags(t.truncations).ctx("batch truncations")?,
        })
    }

    pub fn len(&self) -> usize {
        self.rewards.dims().first().copied().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Rows `start..start + len` (views of the same storage).
    pub fn rows(&self, start: usize, len: usize) -> Result<Batch> {
        let rows = |t: &Tensor, what: &str| batch_rows(t, what, start, len);
        Ok(Batch {
            observations: rows(&self.observations, "observations")?,
            actions: rows(&self.actions, "actions")?,
            rewards: rows(&self.rewards, "rewards")?,
            next_observations: rows(&self.next_observations, "next observations")?,
            terminals: rows(&self.terminals, "terminals")?,
            truncations: rows(&self.truncations, "truncations")?,
        })
    }
}

/// A ring buffer of transitions.
#[derive(Clone, Debug)]
pub struct ReplayBuffer {
    capacity: usize,
    position: usize,
    len: usize,
    columns: TransitionColumns,
}

impl ReplayBuffer {
    /// An empty buffer of `capacity` ≥ 1 transitions.
    pub fn new(capacity: usize) -> Result<ReplayBuffer> {
        ensure!(
            capacity >= 1,
            "a replay buffer needs a capacity of at least 1"
        );
        ensure!(
            capacity <= MAX_CAPACITY,
            "replay capacity {capacity} exceeds the limit of {MAX_CAPACITY}"
        );
        Ok(ReplayBuffer {
            capacity,
            position: 0,
            len: 0,
            columns: TransitionColumns::zeros(capacity),
        })
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The slot the next transition goes to.
    pub fn position(&self) -> usize {
        self.position
    }

    /// Bytes the columns occupy at full capacity.
    pub fn memory_bytes(&self) -> usize {
        let c = &self.columns;
        4 * (c.observations.len() + c.actions.len() + c.rewards.len() + c.next_observations.len())
            + c.terminals.len()
            + c.truncations.len()
    }

    /// The stored transitions in storage order (slot 0 first).
    pub fn stored(&self) -> TransitionsRef<'_> {
        self.columns.view().rows(0, self.len)
    }

    /// Adds transitions, overwriting the oldest once full. Validates everything first (shapes,
    /// finite values, 0/1 flags), so a bad batch leaves the buffer unchanged.
    pub fn push(&mut self, t: TransitionsRef<'_>) -> Result<()> {
        t.validate()?;
        let mut t = t;
        if t.len() > self.capacity {
            // Only the last `capacity` rows survive; write them as if pushed one by one.
            let skip = t.len() - self.capacity;
            self.position = (self.position + skip) % self.capacity;
            t = t.rows(skip, self.capacity);
        }
        let mut done = 0;
        while done < t.len() {
            let n = (t.len() - done).min(self.capacity - self.position);
            self.columns.write_rows(self.position, t.rows(done, n));
            self.position = (self.position + n) % self.capacity;
            done += n;
        }
        self.len = (self.len + t.len()).min(self.capacity);
        Ok(())
    }

    /// Adds the transitions of one autoresetting environment step (see
    /// [`TransitionColumns::from_env_step`]); returns how many were added.
    pub fn push_env_step(
        &mut self,
        prev_observations: &[f32],
        actions: &[f32],
        step: &StepBuffers,
    ) -> Result<usize> {
        let t = TransitionColumns::from_env_step(prev_observations, actions, step)?;
        self.push(t.view())?;
        Ok(t.len())
    }

    /// Adds every transition of a dataset (the last `capacity` if it holds more).
    pub fn push_dataset(&mut self, dataset: &Dataset) -> Result<()> {
        self.push(dataset.transitions())
    }

    /// `batch` slot indices drawn uniformly with replacement.
    pub fn sample_indices<R: Rng + ?Sized>(&self, batch: usize, rng: &mut R) -> Result<Vec<usize>> {
        ensure!(
            !self.is_empty(),
            "cannot sample from an empty replay buffer"
        );
        ensure!(batch >= 1, "a minibatch needs at least one row");
        Ok((0..batch).map(|_| rng.random_range(0..self.len)).collect())
    }

    /// The transitions at `indices` as owned columns.
    pub fn gather(&self, indices: &[usize]) -> Result<TransitionColumns> {
        let mut out = TransitionColumns::default();
        let c = &self.columns;
        out.observations.reserve(indices.len() * OBS_DIM);
        out.next_observations.reserve(indices.len() * OBS_DIM);
        out.actions.reserve(indices.len() * ACT_DIM);
        for &i in indices {
            ensure!(i < self.len, "replay index {i} out of {} stored", self.len);
            out.observations
                .extend_from_slice(&c.observations[i * OBS_DIM..(i + 1) * OBS_DIM]);
            out.actions
                .extend_from_slice(&c.actions[i * ACT_DIM..(i + 1) * ACT_DIM]);
            out.rewards.push(c.rewards[i]);
            out.next_observations
                .extend_from_slice(&c.next_observations[i * OBS_DIM..(i + 1) * OBS_DIM]);
            out.terminals.push(c.terminals[i]);
            out.truncations.push(c.truncations[i]);
        }
        Ok(out)
    }

    /// A uniform minibatch of `batch` transitions as tensors on `device`.
    pub fn sample<R: Rng + ?Sized>(
        &self,
        batch: usize,
        rng: &mut R,
        device: &Device,
    ) -> Result<Batch> {
        let idx = self.sample_indices(batch, rng)?;
        Batch::from_columns(self.gather(&idx)?.view(), device)
    }

    /// Saves the buffer (atomically) so that [`ReplayBuffer::load`] restores it exactly.
    pub fn save(&self, path: &Path) -> Result<()> {
        let t = self.stored();
        let n = self.len;
        let tensors = vec![
            (
                "observations".to_string(),
                f32_view(t.observations, vec![n, OBS_DIM])?,
            ),
            (
                "actions".to_string(),
                f32_view(t.actions, vec![n, ACT_DIM])?,
            ),
            ("rewards".to_string(), f32_view(t.rewards, vec![n])?),
            (
                "next_observations".to_string(),
                f32_view(t.next_observations, vec![n, OBS_DIM])?,
            ),
            ("terminals".to_string(), u8_view(t.terminals, vec![n])?),
            ("truncations".to_string(), u8_view(t.truncations, vec![n])?),
        ];
        let meta = HashMap::from([
            ("format".to_string(), "gyro-replay".to_string()),
            (
                "format_version".to_string(),
                REPLAY_FORMAT_VERSION.to_string(),
            ),
            ("capacity".to_string(), self.capacity.to_string()),
            ("position".to_string(), self.position.to_string()),
            ("len".to_string(), self.len.to_string()),
        ]);
        write_safetensors(path, tensors, meta)?;
        tracing::debug!(path = %path.display(), len = self.len, capacity = self.capacity, "replay buffer saved");
        Ok(())
    }

    /// Restores a buffer written by [`ReplayBuffer::save`], validating every tensor and the
    /// metadata (errors name the file and the tensor).
    pub fn load(path: &Path) -> Result<ReplayBuffer> {
        let file = StFile::read(path)?;
        let c = file.parse()?;
        let bad = |m: String| bad_file(path, m);
        if c.meta("format")? != "gyro-replay" {
            return Err(bad(format!(
                "not a replay file (format {:?})",
                c.meta("format")?
            )));
        }
        let version: u32 = c.meta_parse("format_version")?;
        if version != REPLAY_FORMAT_VERSION {
            return Err(bad(format!(
                "replay format version {version} is not supported ({REPLAY_FORMAT_VERSION})"
            )));
        }
        let capacity: usize = c.meta_parse("capacity")?;
        let position: usize = c.meta_parse("position")?;
        let len: usize = c.meta_parse("len")?;
        let consistent = capacity >= 1
            && len <= capacity
            && position < capacity
            && (len == capacity || position == len);
        if !consistent {
            return Err(bad(format!(
                "inconsistent ring: capacity {capacity}, position {position}, len {len}"
            )));
        }
        let (observations, _) = c.f32_column("observations", &[Some(len), Some(OBS_DIM)])?;
        let (actions, _) = c.f32_column("actions", &[Some(len), Some(ACT_DIM)])?;
        let (rewards, _) = c.f32_column("rewards", &[Some(len)])?;
        let (next_observations, _) =
            c.f32_column("next_observations", &[Some(len), Some(OBS_DIM)])?;
        let terminals = c.flag_column("terminals", len)?;
        let truncations = c.flag_column("truncations", len)?;
        let stored = TransitionColumns {
            observations,
            actions,
            rewards,
            next_observations,
            terminals,
            truncations,
        };
        let mut buffer = ReplayBuffer::new(capacity).map_err(|e| bad(e.to_string()))?;
        buffer.columns.write_rows(0, stored.view());
        buffer.len = len;
        buffer.position = position;
        tracing::debug!(path = %path.display(), len, capacity, "replay buffer restored");
        Ok(buffer)
    }
}

/// Rows `start..start + len` of one field of a batch (a view), its error naming the field.
pub(crate) fn batch_rows(t: &Tensor, what: &str, start: usize, len: usize) -> Result<Tensor> {
    t.narrow(0, start, len)
        .with_ctx(|| format!("batch {what} rows {start}..{}", start + len))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::seeded;
    use crate::transitions::tests::random_columns;

    #[test]
    fn a_million_transitions_fit_in_100_mib() {
        assert_eq!(BYTES_PER_TRANSITION, 86);
        let big = ReplayBuffer::new(1_000_000).unwrap();
        assert_eq!(big.memory_bytes(), 86_000_000);
        assert!(big.memory_bytes() <= 100 * 1024 * 1024);
        let b = ReplayBuffer::new(1000).unwrap();
        assert_eq!(b.memory_bytes(), 1000 * BYTES_PER_TRANSITION);
    }

    #[test]
    fn ring_wraps_around_and_keeps_the_newest() {
        let mut rng = seeded(3);
        let mut b = ReplayBuffer::new(5).unwrap();
        let mut all = TransitionColumns::default();
        for n in [3usize, 4, 1, 12, 2] {
            let c = random_columns(n, &mut rng);
            b.push(c.view()).unwrap();
            all.extend(c.view()).unwrap();
            let total = all.len();
            assert_eq!(b.len(), total.min(5));
            assert_eq!(b.position(), total % 5);
            // slot s holds the newest transition whose global index ≡ s (mod 5)
            for s in 0..b.len() {
                let g = (0..total).rev().find(|g| g % 5 == s).unwrap();
                assert_eq!(
                    b.stored().rewards[s],
                    all.rewards[g],
                    "after {total}: slot {s}"
                );
                assert_eq!(
                    b.stored().observations[s * 9..s * 9 + 9],
                    all.observations[g * 9..g * 9 + 9]
                );
            }
        }
    }

    #[test]
    fn bad_batches_leave_the_buffer_unchanged() {
        let mut rng = seeded(4);
        let mut b = ReplayBuffer::new(8).unwrap();
        b.push(random_columns(3, &mut rng).view()).unwrap();
        let before = b.stored().rewards.to_vec();
        let mut bad = random_columns(2, &mut rng);
        bad.actions[3] = f32::NAN;
        assert!(b.push(bad.view()).is_err());
        bad.actions[3] = 0.0;
        bad.terminals.pop();
        assert!(b.push(bad.view()).is_err());
        assert_eq!(b.len(), 3);
        assert_eq!(b.stored().rewards, &before[..]);
        assert!(ReplayBuffer::new(0).is_err());
        assert!(ReplayBuffer::new(4)
            .unwrap()
            .sample_indices(2, &mut rng)
            .is_err());
        assert!(b.gather(&[3]).is_err());
    }

    #[test]
    fn sampling_is_deterministic_per_seed_and_uniform() {
        let mut b = ReplayBuffer::new(100).unwrap();
        b.push(random_columns(50, &mut seeded(5)).view()).unwrap();
        let i1 = b.sample_indices(64, &mut seeded(9)).unwrap();
        let i2 = b.sample_indices(64, &mut seeded(9)).unwrap();
        let i3 = b.sample_indices(64, &mut seeded(10)).unwrap();
        assert_eq!(i1, i2);
        assert_ne!(i1, i3);
        assert!(i1.iter().all(|&i| i < 50));
        let mut counts = [0usize; 50];
        for i in b.sample_indices(50_000, &mut seeded(11)).unwrap() {
            counts[i] += 1;
        }
        assert!(
            counts.iter().all(|&c| (800..1200).contains(&c)),
            "{counts:?}"
        );
        // tensors hold the gathered rows
        let batch = b.sample(16, &mut seeded(9), &Device::Cpu).unwrap();
        assert_eq!(batch.observations.dims(), &[16, 9]);
        assert_eq!(batch.actions.dims(), &[16, 2]);
        assert_eq!(batch.rewards.dims(), &[16]);
        let r: Vec<f32> = batch.rewards.to_vec1().unwrap();
        let expect: Vec<f32> = i1[..16].iter().map(|&i| b.stored().rewards[i]).collect();
        assert_eq!(r, expect);
        let t: Vec<f32> = batch.terminals.to_vec1().unwrap();
        let expect: Vec<f32> = i1[..16]
            .iter()
            .map(|&i| b.stored().terminals[i] as f32)
            .collect();
        assert_eq!(t, expect);
    }

    #[test]
    fn save_restore_round_trip_is_bit_exact() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = seeded(6);
        for (cap, n) in [(7usize, 4usize), (7, 19)] {
            let path = dir.path().join(format!("replay-{cap}-{n}.safetensors"));
            let mut b = ReplayBuffer::new(cap).unwrap();
            let mut c = random_columns(n, &mut rng);
            c.observations[0] = -0.0;
            c.rewards[n - 1] = f32::MIN_POSITIVE / 4.0; // subnormal
            b.push(c.view()).unwrap();
            b.save(&path).unwrap();
            let r = ReplayBuffer::load(&path).unwrap();
            assert_eq!(
                (r.capacity(), r.len(), r.position()),
                (b.capacity(), b.len(), b.position())
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let (x, y) = (b.stored(), r.stored());
            assert_eq!(bits(x.observations), bits(y.observations));
            assert_eq!(bits(x.actions), bits(y.actions));
            assert_eq!(bits(x.rewards), bits(y.rewards));
            assert_eq!(bits(x.next_observations), bits(y.next_observations));
            assert_eq!(x.terminals, y.terminals);
            assert_eq!(x.truncations, y.truncations);
            // the restored ring continues exactly like the original
            let more = random_columns(3, &mut rng);
            let (mut b2, mut r2) = (b.clone(), r);
            b2.push(more.view()).unwrap();
            r2.push(more.view()).unwrap();
            assert_eq!(bits(b2.stored().rewards), bits(r2.stored().rewards));
            assert_eq!(
                b2.sample_indices(10, &mut seeded(1)).unwrap(),
                r2.sample_indices(10, &mut seeded(1)).unwrap()
            );
        }
    }

    #[test]
    fn corrupt_replay_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.safetensors");
        let mut b = ReplayBuffer::new(10).unwrap();
        b.push(random_columns(6, &mut seeded(2)).view()).unwrap();
        b.save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() - 10]).unwrap();
        assert!(ReplayBuffer::load(&cut).is_err());
        assert!(ReplayBuffer::load(&dir.path().join("none")).is_err());
        // a dataset file is not a replay file
        let ds = Dataset::new(
            crate::dataset::DatasetMeta::new(gyro_sim::EnvConfig::default(), "x", 1, 1),
            random_columns(2, &mut seeded(3)),
        )
        .unwrap();
        let dpath = dir.path().join("d.safetensors");
        ds.save(&dpath).unwrap();
        let e = ReplayBuffer::load(&dpath).unwrap_err().to_string();
        assert!(e.contains("format"), "{e}");
    }

    #[test]
    fn a_dataset_loads_into_the_buffer() {
        let cols = random_columns(12, &mut seeded(8));
        let ds = Dataset::new(
            crate::dataset::DatasetMeta::new(gyro_sim::EnvConfig::default(), "random", 1, 3),
            cols.clone(),
        )
        .unwrap();
        let mut b = ReplayBuffer::new(20).unwrap();
        b.push_dataset(&ds).unwrap();
        assert_eq!(b.len(), 12);
        assert_eq!(b.stored().next_observations, &cols.next_observations[..]);
        let mut small = ReplayBuffer::new(5).unwrap();
        small.push_dataset(&ds).unwrap();
        assert_eq!(small.len(), 5);
        let mut stored: Vec<f32> = small.stored().rewards.to_vec();
        stored.sort_by(f32::total_cmp);
        let mut newest = cols.rewards[7..].to_vec();
        newest.sort_by(f32::total_cmp);
        assert_eq!(stored, newest);
    }
}
