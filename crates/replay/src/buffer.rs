//! The replay buffer: executed steps in memory, chunk transitions on demand.
//!
//! The buffer holds whole episodes of *executed* steps, demonstrations and
//! online episodes side by side, each tagged with its [`EpisodeKind`].
//! Evaluation rollouts never enter it. A chunk transition is assembled at
//! sample time from contiguous executed steps, so a human intervention inside
//! a chunk is simply what was executed.
//!
//! Sampling draws a [`ChunkStart`] uniformly over every step of the episodes a
//! [`SampleFrom`] filter selects (every step is a valid start; a chunk that
//! runs past the episode's end is padded), and [`ReplayBuffer::chunk`] turns a
//! start into a [`ChunkTransition`] for a [`ChunkSpec`]:
//!
//! - `actions`: the `C` executed actions from `t`, padded past the end by
//!   repeating the last executed one; `base_actions` the same over `H`.
//! - `reward`: `sum_{k < k_real} gamma^k r_{t+k}` with `k_real = min(C *
//!   n_step, len - t)`, stopping at a terminated step.
//! - `discount`: `gamma^k_real`; `done`: a terminated step was summed (then
//!   the learner does not bootstrap). A truncated episode is not done: its
//!   last chunk bootstraps from the episode's final observation, unless the
//!   spec's [`Timeout::Terminal`] makes a time-limit step end it like a
//!   terminated one. With [`Takeover::Terminal`], a chunk the policy began
//!   ends (done, no bootstrap) before the first step a human took over.
//!
//! With an [`EpisodeStore`] behind it, every inserted episode is written
//! durably before the buffer holds it, and [`ReplayBuffer::open`] loads the
//! store back.

use std::collections::BTreeSet;
use std::fmt;
use std::path::PathBuf;

use expo_core::{Episode, EpisodeKind, EpisodeMeta, Observation, Source, StepRecord};
use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::store::{EpisodeFile, EpisodeStore, EpisodeWriter, StoreError, StoreHeader};

/// What the buffer refuses, and why.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum BufferError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("episode {id} cannot go into the replay buffer: {problem}")]
    InvalidEpisode { id: u64, problem: EpisodeProblem },
    #[error("stored episode {path} (id {id}) cannot be loaded into the replay buffer: {problem}")]
    InvalidStoredEpisode {
        id: u64,
        path: PathBuf,
        problem: EpisodeProblem,
    },
    #[error("this replay buffer has no episode store to write to or reopen from")]
    NoStore,
    #[error("cannot sample from {filter}: none of the {held} episodes in the buffer match")]
    NothingToSample { filter: SampleFrom, held: usize },
    #[error("demo_fraction is {fraction}, expected a share in [0, 1]")]
    BadDemoFraction { fraction: f32 },
    #[error("chunk spec has chunk_len 0, expected at least 1 action per chunk")]
    ZeroChunkLen,
    #[error("chunk spec has horizon {horizon} < chunk_len {chunk_len}; the base policy's chunk must cover the executed one")]
    HorizonTooShort { horizon: usize, chunk_len: usize },
    #[error("chunk spec has n_step 0, expected a return over at least 1 chunk")]
    ZeroNStep,
    #[error("chunk spec has gamma {gamma}, expected a discount in (0, 1]")]
    BadGamma { gamma: f32 },
    #[error("chunk start names episode {episode}, but the buffer holds {held} episodes")]
    NoSuchEpisode { episode: usize, held: usize },
    #[error("chunk start names step {t} of episode {episode}, which has {len} steps")]
    StepOutOfRange {
        episode: usize,
        t: usize,
        len: usize,
    },
}

/// Why an episode cannot be held by the buffer.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum EpisodeProblem {
    #[error("it is an Evaluation episode; evaluation rollouts never train the learner")]
    Evaluation,
    #[error("it has no steps; a chunk starts at an executed step")]
    NoSteps,
    #[error("the buffer already holds an episode with this id")]
    DuplicateId,
    #[error("step {index} has an action of {got} values, expected {expected} like the rest of the buffer")]
    ActionDim {
        index: usize,
        expected: usize,
        got: usize,
    },
    #[error("step {index} is terminated but the episode goes on to {len} steps; nothing may follow a terminated step")]
    StepsAfterTermination { index: usize, len: usize },
}

/// Which episodes a sample may come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SampleFrom {
    /// Every episode in the buffer.
    All,
    /// Episodes of kind [`EpisodeKind::Demonstration`].
    Demonstrations,
    /// Episodes of kind [`EpisodeKind::Online`].
    Online,
    /// Episodes of either kind whose last step has `success`.
    SuccessfulOnly,
    /// Demonstrations whole, plus every human segment (a maximal run of
    /// `Source::Human` steps) of online episodes: the imitation data of
    /// HG-DAgger. A chunk starting near a segment's end runs on into the
    /// steps after it.
    DemosAndHuman,
    /// Successful episodes without the steps a person had to rescue: an
    /// online episode a human stepped into keeps its human segments and the
    /// policy's steps after the last of them, not the policy's steps before
    /// a takeover (a stall the person ended: imitating it teaches the base
    /// policy to stall until someone steps in).
    SuccessfulUnrescued,
}

/// The maximal runs of `Source::Human` steps of `episode`, `(first, len)`.
fn human_runs(episode: &Episode) -> Vec<(usize, usize)> {
    let mut runs = Vec::new();
    let mut start = None;
    for (t, s) in episode.steps.iter().enumerate() {
        match (s.source == Source::Human, start) {
            (true, None) => start = Some(t),
            (false, Some(a)) => {
                runs.push((a, t - a));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(a) = start {
        runs.push((a, episode.len() - a));
    }
    runs
}

impl SampleFrom {
    /// Every filter, in declaration order.
    pub const ALL: [SampleFrom; 6] = [
        SampleFrom::All,
        SampleFrom::Demonstrations,
        SampleFrom::Online,
        SampleFrom::SuccessfulOnly,
        SampleFrom::DemosAndHuman,
        SampleFrom::SuccessfulUnrescued,
    ];

    /// Whether `episode` passes this filter (wholly or in part).
    pub fn matches(self, episode: &Episode) -> bool {
        !self.segments(episode).is_empty()
    }

    /// The `(first step, steps)` runs of `episode` this filter selects.
    pub fn segments(self, episode: &Episode) -> Vec<(usize, usize)> {
        let whole = vec![(0, episode.len())];
        let take = match self {
            SampleFrom::All => true,
            SampleFrom::Demonstrations => episode.meta.kind == EpisodeKind::Demonstration,
            SampleFrom::Online => episode.meta.kind == EpisodeKind::Online,
            SampleFrom::SuccessfulOnly => episode.success(),
            SampleFrom::DemosAndHuman if episode.meta.kind == EpisodeKind::Demonstration => true,
            SampleFrom::DemosAndHuman => return human_runs(episode),
            SampleFrom::SuccessfulUnrescued if episode.success() => {
                let mut runs = human_runs(episode);
                // The last human segment runs on to the episode's end.
                match runs.last_mut() {
                    Some(last) => last.1 = episode.len() - last.0,
                    None => runs = whole,
                }
                return runs;
            }
            SampleFrom::SuccessfulUnrescued => false,
        };
        if take && !episode.is_empty() {
            whole
        } else {
            Vec::new()
        }
    }
}

impl fmt::Display for SampleFrom {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SampleFrom::All => "all episodes",
            SampleFrom::Demonstrations => "demonstrations",
            SampleFrom::Online => "online episodes",
            SampleFrom::SuccessfulOnly => "successful episodes",
            SampleFrom::DemosAndHuman => "demonstrations and human segments",
            SampleFrom::SuccessfulUnrescued => {
                "successful episodes without the steps a person rescued"
            }
        })
    }
}

/// Where a chunk starts: step `t` of the buffer's episode number `episode`
/// (an index into [`ReplayBuffer::episodes`], not an episode id).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ChunkStart {
    pub episode: usize,
    pub t: usize,
}

/// The shape of the chunk transitions the learner trains on.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkSpec {
    /// `C`: actions executed per chunk (the critic's and edit policy's input).
    pub chunk_len: usize,
    /// `H >= C`: actions in the base policy's chunk (the flow-matching target).
    pub horizon: usize,
    /// Discount per env step, in (0, 1].
    pub gamma: f32,
    /// Chunks summed into the return (`>= 1`); the return covers `C * n_step` steps.
    pub n_step: usize,
    /// What an episode's time limit means to the return (see [`Timeout`]).
    #[serde(default)]
    pub timeout: Timeout,
    /// What a human taking over means to the return of a chunk the policy
    /// began (see [`Takeover`]).
    #[serde(default)]
    pub takeover: Takeover,
}

/// What a human taking over inside a chunk transition that starts at a
/// policy step means to it. Chunks that start at a human (or
/// demonstration) step are the same either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Takeover {
    /// The paper's and the authors': the executed chunk, the policy's steps
    /// then the human's, is one transition whose return runs on and
    /// bootstraps past the takeover. A policy that stalls until the person
    /// steps in then earns the person's success.
    #[default]
    Bootstrap,
    /// The transition stops before the first human step: done, with the
    /// reward earned until then (no bootstrap), its actions the policy's
    /// own, padded by repeating the last of them. A state the person had to
    /// rescue is worth nothing to the policy, as it is in an evaluation
    /// where nobody rescues it (an intervention as a failure signal, the
    /// idea of RLIF).
    Terminal,
}

impl fmt::Display for Takeover {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Takeover::Bootstrap => "bootstrap",
            Takeover::Terminal => "terminal",
        })
    }
}

/// What the last step of an episode that hit its time limit (`truncated`)
/// means to a chunk transition that reaches it. An episode cut short for
/// another reason (an actor that vanished) has no truncated step and always
/// bootstraps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Timeout {
    /// Not a terminal state: the last chunk bootstraps from the episode's
    /// final observation (the observation carries no clock, so the state
    /// after a time-out looks like any other).
    #[default]
    Bootstrap,
    /// Terminal, as the EXPO-FT authors' `masks` treat every episode end:
    /// the return stops there and nothing is bootstrapped, so running out of
    /// time is worth what it earned, never what the critic hopes for later.
    Terminal,
}

impl fmt::Display for Timeout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Timeout::Bootstrap => "bootstrap",
            Timeout::Terminal => "terminal",
        })
    }
}

impl ChunkSpec {
    /// Checks `C >= 1`, `H >= C`, `n_step >= 1` and `gamma` in (0, 1].
    pub fn validate(&self) -> Result<(), BufferError> {
        if self.chunk_len == 0 {
            return Err(BufferError::ZeroChunkLen);
        }
        if self.horizon < self.chunk_len {
            return Err(BufferError::HorizonTooShort {
                horizon: self.horizon,
                chunk_len: self.chunk_len,
            });
        }
        if self.n_step == 0 {
            return Err(BufferError::ZeroNStep);
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(BufferError::BadGamma { gamma: self.gamma });
        }
        Ok(())
    }

    /// Env steps the return covers: `C * n_step`.
    pub fn return_steps(&self) -> usize {
        self.chunk_len.saturating_mul(self.n_step)
    }
}

/// One chunk transition `(s_t, a_{t..t+C}, R, s_{t+k_real}, done)` plus the
/// base policy's target, borrowed from the buffer where it can be.
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkTransition<'a> {
    /// `s_t`, the observation the chunk was chosen from.
    pub observation: &'a Observation,
    /// The executed `a_{t..t+C}`, flattened `C * action_dim`; past the
    /// episode's end padded by repeating its last executed action.
    pub actions: Vec<f32>,
    /// How many of the `C` actions were executed (the rest is padding).
    pub valid: usize,
    /// `sum_{k < k_real} gamma^k r_{t+k}`.
    pub reward: f32,
    /// `gamma^k_real`, the bootstrap factor (applied by the learner only when
    /// `done` is false).
    pub discount: f32,
    /// A terminated step was summed: no bootstrap.
    pub done: bool,
    /// `s_{t+k_real}`: that step's observation, or the episode's
    /// `final_observation` when `t + k_real` is its length.
    pub next_observation: &'a Observation,
    /// The executed `a_{t..t+H}`, flattened `H * action_dim`, padded like
    /// `actions`: the target of the base policy's flow-matching loss.
    pub base_actions: Vec<f32>,
    /// How many of the `H` base actions were executed.
    pub base_valid: usize,
    /// Any of the `C` executed actions came from a human.
    pub any_human: bool,
    /// The kind of the episode the chunk comes from.
    pub kind: EpisodeKind,
}

/// Demonstrations and online episodes of executed steps, optionally backed
/// by an [`EpisodeStore`].
pub struct ReplayBuffer {
    /// In insertion order (ascending id for the ones loaded by `open`).
    episodes: Vec<Episode>,
    store: Option<EpisodeStore>,
    ids: BTreeSet<u64>,
    next_id: u64,
    /// Fixed by the first episode; every later step must match it.
    action_dim: Option<usize>,
    skipped_incomplete: Vec<u64>,
    indices: FilterIndices,
}

impl ReplayBuffer {
    /// An empty buffer that keeps its episodes only in memory.
    pub fn in_memory() -> Self {
        Self {
            episodes: Vec::new(),
            store: None,
            ids: BTreeSet::new(),
            next_id: 0,
            action_dim: None,
            skipped_incomplete: Vec::new(),
            indices: FilterIndices::default(),
        }
    }

    /// A buffer over `store` (from [`EpisodeStore::create_or_open`]), holding
    /// every complete Demonstration and Online episode in it, ascending by
    /// id. Evaluation episodes stay on disk; incomplete episode files (of any
    /// kind) are skipped and their ids reported by
    /// [`Self::skipped_incomplete`]. A stored episode the buffer cannot hold
    /// (see [`EpisodeProblem`]) is an error naming its file.
    pub fn open(store: EpisodeStore) -> Result<Self, BufferError> {
        let mut buffer = Self::in_memory();
        buffer.next_id = store.next_id()?;
        for id in store.episode_ids()? {
            let episode = match store.read(id)? {
                EpisodeFile::Incomplete { .. } => {
                    buffer.skipped_incomplete.push(id);
                    continue;
                }
                EpisodeFile::Complete(episode) => episode,
            };
            if episode.meta.kind == EpisodeKind::Evaluation {
                continue;
            }
            buffer
                .check(&episode)
                .map_err(|problem| BufferError::InvalidStoredEpisode {
                    id,
                    path: store.episode_path(id),
                    problem,
                })?;
            buffer.push(episode);
        }
        buffer.store = Some(store);
        Ok(buffer)
    }

    /// Adds a Demonstration or Online episode. The caller sets `meta.id`
    /// (see [`Self::next_episode_id`]); an id already held, or already in the
    /// store, is refused. With a store, the episode is checked against the
    /// store's specs and written durably before the buffer holds it; a
    /// refused episode leaves nothing on disk.
    pub fn insert(&mut self, episode: Episode) -> Result<(), BufferError> {
        self.check_insertable(&episode)?;
        if let Some(store) = &self.store {
            store.write_episode(&episode)?;
        }
        self.push(episode);
        Ok(())
    }

    /// [`Self::check`], and against the store's specs when there is one.
    fn check_insertable(&self, episode: &Episode) -> Result<(), BufferError> {
        self.check(episode)
            .map_err(|problem| BufferError::InvalidEpisode {
                id: episode.meta.id,
                problem,
            })?;
        if let Some(store) = &self.store {
            check_against_store(store.header(), episode)?;
        }
        Ok(())
    }

    /// Reserves the next episode id for an episode that will be written
    /// step by step ([`Self::begin`]); later ids skip it.
    pub fn reserve_id(&mut self) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    /// Starts writing an episode to the store as it happens (none without a
    /// store); finish it with the writer, then [`Self::insert_written`].
    pub fn begin(&self, meta: EpisodeMeta) -> Result<Option<EpisodeWriter>, BufferError> {
        match &self.store {
            Some(store) => Ok(Some(store.begin(meta)?)),
            None => Ok(None),
        }
    }

    /// Reads an episode file of the store as it is on disk.
    pub fn read_stored(&self, id: u64) -> Result<EpisodeFile, BufferError> {
        match &self.store {
            Some(store) => Ok(store.read(id)?),
            None => Err(BufferError::NoStore),
        }
    }

    /// Reopens an incomplete episode of the store (see [`EpisodeStore::reopen`]).
    pub fn reopen(
        &self,
        id: u64,
    ) -> Result<(EpisodeWriter, EpisodeMeta, Vec<StepRecord>), BufferError> {
        match &self.store {
            Some(store) => Ok(store.reopen(id)?),
            None => Err(BufferError::NoStore),
        }
    }

    /// Holds an episode that its writer already made durable in the store
    /// (the same checks as [`Self::insert`], nothing written).
    pub fn insert_written(&mut self, episode: Episode) -> Result<(), BufferError> {
        self.check_insertable(&episode)?;
        self.skipped_incomplete.retain(|&id| id != episode.meta.id);
        self.push(episode);
        Ok(())
    }

    /// One past the largest episode id held, or found in the store when it
    /// was opened (Evaluation and incomplete files included); 0 for a new
    /// buffer. Files written to the store's directory by others after `open`
    /// are not seen.
    pub fn next_episode_id(&self) -> u64 {
        self.next_id
    }

    /// Steps (valid chunk starts) in the episodes `filter` selects.
    pub fn len_steps(&self, filter: SampleFrom) -> usize {
        self.indices.get(filter).total_steps()
    }

    /// Episodes `filter` selects.
    pub fn num_episodes(&self, filter: SampleFrom) -> usize {
        // Runs of one episode are pushed together: count where it changes.
        let e = &self.indices.get(filter).episodes;
        (0..e.len()).filter(|&i| i == 0 || e[i - 1] != e[i]).count()
    }

    /// Every episode held, in insertion order; [`ChunkStart::episode`]
    /// indexes this slice.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Ids of the incomplete episode files `open` skipped, ascending.
    pub fn skipped_incomplete(&self) -> &[u64] {
        &self.skipped_incomplete
    }

    /// The action dimension of every step held; `None` while empty.
    pub fn action_dim(&self) -> Option<usize> {
        self.action_dim
    }

    /// `n` chunk starts drawn uniformly, with replacement, over every step of
    /// the episodes `filter` selects (longer episodes are drawn more often).
    /// An error when no episode matches.
    pub fn sample_starts<R: Rng + ?Sized>(
        &self,
        n: usize,
        filter: SampleFrom,
        rng: &mut R,
    ) -> Result<Vec<ChunkStart>, BufferError> {
        let index = self.nonempty_index(filter)?;
        Ok((0..n).map(|_| index.sample(rng)).collect())
    }

    /// RLPD-style mixed batch: `round(n * demo_fraction)` starts drawn as by
    /// [`Self::sample_starts`] from demonstrations, then the rest from online
    /// episodes. When one side is empty, all `n` come from the other; when
    /// both are, it is an error.
    pub fn sample_mixed<R: Rng + ?Sized>(
        &self,
        n: usize,
        demo_fraction: f32,
        rng: &mut R,
    ) -> Result<Vec<ChunkStart>, BufferError> {
        self.sample_mixed_from(n, demo_fraction, SampleFrom::Demonstrations, rng)
    }

    /// [`Self::sample_mixed`] with another filter on the demonstration side:
    /// HIL-SERL's RLPD batch takes [`SampleFrom::DemosAndHuman`] there (its
    /// demo buffer, which the interventions join), the online side stays
    /// every online episode.
    pub fn sample_mixed_from<R: Rng + ?Sized>(
        &self,
        n: usize,
        demo_fraction: f32,
        demo_side: SampleFrom,
        rng: &mut R,
    ) -> Result<Vec<ChunkStart>, BufferError> {
        if !(0.0..=1.0).contains(&demo_fraction) {
            return Err(BufferError::BadDemoFraction {
                fraction: demo_fraction,
            });
        }
        self.nonempty_index(SampleFrom::All)?;
        let demos = self.indices.get(demo_side);
        let online = self.indices.get(SampleFrom::Online);
        let n_demo = if online.is_empty() {
            n
        } else if demos.is_empty() {
            0
        } else {
            let share = (n as f64 * f64::from(demo_fraction)).round() as usize;
            share.min(n)
        };
        let mut starts = Vec::with_capacity(n);
        starts.extend((0..n_demo).map(|_| demos.sample(rng)));
        starts.extend((n_demo..n).map(|_| online.sample(rng)));
        Ok(starts)
    }

    /// Assembles the chunk transition that starts at `start` (see the module
    /// docs for every field).
    pub fn chunk(
        &self,
        start: ChunkStart,
        spec: &ChunkSpec,
    ) -> Result<ChunkTransition<'_>, BufferError> {
        spec.validate()?;
        let episode = self
            .episodes
            .get(start.episode)
            .ok_or(BufferError::NoSuchEpisode {
                episode: start.episode,
                held: self.episodes.len(),
            })?;
        if start.t >= episode.len() {
            return Err(BufferError::StepOutOfRange {
                episode: start.episode,
                t: start.t,
                len: episode.len(),
            });
        }
        // Non-empty: t < len.
        let ahead = &episode.steps[start.t..];
        let base = padded_actions(ahead, spec.horizon);
        // With terminal takeovers, a chunk the policy began ends before the
        // first human step (k >= 1: the first step is the policy's).
        let takeover = (spec.takeover == Takeover::Terminal && ahead[0].source != Source::Human)
            .then(|| {
                ahead
                    .iter()
                    .take(spec.return_steps())
                    .position(|step| step.source == Source::Human)
            })
            .flatten();
        let own = &ahead[..takeover.unwrap_or(ahead.len())];
        let actions = padded_actions(own, spec.chunk_len);
        let mut ret = discounted_return(own, spec);
        if takeover.is_some_and(|k| ret.steps == k) {
            ret.done = true;
        }
        let next_observation = ahead
            .get(ret.steps)
            .map_or(&episode.final_observation, |step| &step.observation);
        let any_human = ahead[..actions.valid]
            .iter()
            .any(|step| step.source == Source::Human);
        Ok(ChunkTransition {
            observation: &ahead[0].observation,
            actions: actions.values,
            valid: actions.valid,
            reward: ret.reward,
            discount: ret.discount,
            done: ret.done,
            next_observation,
            base_actions: base.values,
            base_valid: base.valid,
            any_human,
            kind: episode.meta.kind,
        })
    }

    /// Why `episode` cannot join the buffer, if it cannot.
    fn check(&self, episode: &Episode) -> Result<(), EpisodeProblem> {
        if episode.meta.kind == EpisodeKind::Evaluation {
            return Err(EpisodeProblem::Evaluation);
        }
        let Some(first) = episode.steps.first() else {
            return Err(EpisodeProblem::NoSteps);
        };
        if self.ids.contains(&episode.meta.id) {
            return Err(EpisodeProblem::DuplicateId);
        }
        let expected = self.action_dim.unwrap_or(first.action.len());
        let len = episode.len();
        for (index, step) in episode.steps.iter().enumerate() {
            if step.action.len() != expected {
                return Err(EpisodeProblem::ActionDim {
                    index,
                    expected,
                    got: step.action.len(),
                });
            }
            if step.terminated && index + 1 < len {
                return Err(EpisodeProblem::StepsAfterTermination { index, len });
            }
        }
        Ok(())
    }

    /// Holds a checked episode.
    fn push(&mut self, episode: Episode) {
        let position = self.episodes.len();
        for filter in SampleFrom::ALL {
            for (first, len) in filter.segments(&episode) {
                self.indices.get_mut(filter).push(position, first, len);
            }
        }
        if let Some(first) = episode.steps.first() {
            self.action_dim.get_or_insert(first.action.len());
        }
        let id = episode.meta.id;
        self.ids.insert(id);
        self.next_id = self.next_id.max(id.saturating_add(1));
        self.episodes.push(episode);
    }

    fn nonempty_index(&self, filter: SampleFrom) -> Result<&FilterIndex, BufferError> {
        let index = self.indices.get(filter);
        if index.is_empty() {
            return Err(BufferError::NothingToSample {
                filter,
                held: self.episodes.len(),
            });
        }
        Ok(index)
    }
}

/// The runs of steps one filter selects (whole episodes, or segments of
/// them), with running step totals so that a uniform draw over steps is
/// one binary search.
#[derive(Default)]
struct FilterIndex {
    /// Positions in `ReplayBuffer::episodes`.
    episodes: Vec<usize>,
    /// The first step of each run within its episode.
    firsts: Vec<usize>,
    /// `step_ends[i]`: steps in runs `..=i`.
    step_ends: Vec<usize>,
}

impl FilterIndex {
    fn push(&mut self, episode: usize, first: usize, len: usize) {
        self.episodes.push(episode);
        self.firsts.push(first);
        self.step_ends.push(self.total_steps() + len);
    }

    fn total_steps(&self) -> usize {
        self.step_ends.last().copied().unwrap_or(0)
    }

    fn is_empty(&self) -> bool {
        self.total_steps() == 0
    }

    /// A uniform step; callers make sure the index is not empty.
    fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> ChunkStart {
        let step = rng.random_range(0..self.total_steps());
        let slot = self.step_ends.partition_point(|&end| end <= step);
        let first_step = slot.checked_sub(1).map_or(0, |prev| self.step_ends[prev]);
        ChunkStart {
            episode: self.episodes[slot],
            t: self.firsts[slot] + step - first_step,
        }
    }
}

/// One [`FilterIndex`] per [`SampleFrom`].
#[derive(Default)]
struct FilterIndices {
    all: FilterIndex,
    demonstrations: FilterIndex,
    online: FilterIndex,
    successful: FilterIndex,
    demos_and_human: FilterIndex,
    successful_unrescued: FilterIndex,
}

impl FilterIndices {
    fn get(&self, filter: SampleFrom) -> &FilterIndex {
        match filter {
            SampleFrom::All => &self.all,
            SampleFrom::Demonstrations => &self.demonstrations,
            SampleFrom::Online => &self.online,
            SampleFrom::SuccessfulOnly => &self.successful,
            SampleFrom::DemosAndHuman => &self.demos_and_human,
            SampleFrom::SuccessfulUnrescued => &self.successful_unrescued,
        }
    }

    fn get_mut(&mut self, filter: SampleFrom) -> &mut FilterIndex {
        match filter {
            SampleFrom::All => &mut self.all,
            SampleFrom::Demonstrations => &mut self.demonstrations,
            SampleFrom::Online => &mut self.online,
            SampleFrom::SuccessfulOnly => &mut self.successful,
            SampleFrom::DemosAndHuman => &mut self.demos_and_human,
            SampleFrom::SuccessfulUnrescued => &mut self.successful_unrescued,
        }
    }
}

/// `count` actions from the start of `steps`, flattened.
struct PaddedActions {
    values: Vec<f32>,
    /// How many were executed; the rest repeat the last of those.
    valid: usize,
}

/// `steps` is non-empty.
fn padded_actions(steps: &[StepRecord], count: usize) -> PaddedActions {
    let valid = count.min(steps.len());
    let executed = &steps[..valid];
    let last = &executed[valid - 1].action;
    let mut values = Vec::with_capacity(count * last.len());
    for step in executed {
        values.extend_from_slice(step.action.as_slice());
    }
    for _ in valid..count {
        values.extend_from_slice(last.as_slice());
    }
    PaddedActions { values, valid }
}

/// The discounted sum of rewards over the first steps of a chunk transition.
struct DiscountedReturn {
    reward: f32,
    /// `gamma^steps`.
    discount: f32,
    /// `k_real`: steps summed.
    steps: usize,
    done: bool,
}

/// Sums `gamma^k r_k` over the first `spec.return_steps()` of `steps`,
/// stopping after a terminated step (or a truncated one, with
/// [`Timeout::Terminal`]).
fn discounted_return(steps: &[StepRecord], spec: &ChunkSpec) -> DiscountedReturn {
    let gamma = spec.gamma;
    let timeout_ends = spec.timeout == Timeout::Terminal;
    let mut ret = DiscountedReturn {
        reward: 0.0,
        discount: 1.0,
        steps: 0,
        done: false,
    };
    for step in steps.iter().take(spec.return_steps()) {
        ret.reward += ret.discount * step.reward;
        ret.discount *= gamma;
        ret.steps += 1;
        if step.terminated || (timeout_ends && step.truncated) {
            ret.done = true;
            break;
        }
    }
    ret
}

/// The store's own step check, run on the whole episode before any of it is
/// written, so that a refused episode leaves no partial file behind.
fn check_against_store(header: &StoreHeader, episode: &Episode) -> Result<(), StoreError> {
    let bad = |index: usize| {
        move |source| StoreError::BadStep {
            id: episode.meta.id,
            index,
            source,
        }
    };
    for (index, step) in episode.steps.iter().enumerate() {
        header
            .observation_spec
            .validate(&step.observation)
            .map_err(bad(index))?;
        header
            .action_spec
            .validate(&step.action)
            .map_err(bad(index))?;
    }
    header
        .observation_spec
        .validate(&episode.final_observation)
        .map_err(bad(episode.len()))
}
