//! Remote actors: where a run's online experience comes from, and the hook through which the
//! training loop serves others between its updates.
//!
//! A run's online phase either steps its own environment source ([`ActorMode::Local`], the
//! default) or learns from transitions that remote actors push to it ([`ActorMode::Remote`],
//! setting `actors=remote`). In both modes the loop owns the algorithm and the replay buffer; it
//! lends them to an [`ActorHub`] between updates (never during one), which answers action
//! requests with the current policy and adds pushed transitions to the replay. So a policy is
//! never read while it is being updated, and nobody else holds a lock across an update.
//!
//! # The remote online phase
//! The budget is the same as with local environments: `online_steps` batched steps of
//! `num_envs` transitions each, with `updates_per_step` updates after each. Remotely, a "batched
//! step" is `num_envs` transitions received: every time the received count passes another
//! multiple of `num_envs`, the loop makes `updates_per_step` updates (once the replay holds a
//! batch), so the update-to-data ratio is the one a local run of the same spec has. While not
//! enough has arrived, the loop waits in the hub (serving action requests) and checks for a stop
//! every [`REMOTE_POLL`]. Transitions pushed during the offline phase go into the replay at once
//! and count towards the online budget. The phase ends when `online_steps × num_envs`
//! transitions have arrived and their updates are done; the run then evaluates and finishes.
//! Warm-up with random actions is the actors' business (they act with `explore`).

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::algo::Algorithm;
use crate::error::Result;
use crate::replay::ReplayBuffer;

/// How long the remote online phase waits in [`ActorHub::serve`] before checking for a stop.
pub const REMOTE_POLL: Duration = Duration::from_millis(50);

/// Where the online phase's experience comes from (the run setting `actors`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActorMode {
    /// The run steps its own environment source (in process or on sim servers).
    #[default]
    Local,
    /// Remote actors push transitions; the run steps no environment.
    Remote,
}

impl ActorMode {
    /// Parses a setting value: `local` or `remote`.
    pub fn parse(value: &str) -> Result<ActorMode> {
        match value {
            "local" => Ok(ActorMode::Local),
            "remote" => Ok(ActorMode::Remote),
            other => Err(crate::error::invalid(format!(
                "actors: `{other}` is neither `local` (the run steps its own environments) nor \
                 `remote` (remote actors push transitions)"
            ))),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            ActorMode::Local => "local",
            ActorMode::Remote => "remote",
        }
    }
}

/// Work the training loop does for others between updates (see the module docs).
pub trait ActorHub: Send {
    /// Answers every pending action request with `algo` (the policy after `updates` updates) and
    /// adds every pending pushed batch to `replay`; returns the number of transitions added. With
    /// `wait`, blocks up to that long for the first request or batch when none is pending.
    /// An error ends the run; a bad request must be answered, not returned.
    fn serve(
        &mut self,
        algo: &mut dyn Algorithm,
        replay: &mut ReplayBuffer,
        updates: u64,
        wait: Option<Duration>,
    ) -> Result<usize>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_and_serialize_by_name() {
        assert_eq!(ActorMode::parse("remote").unwrap(), ActorMode::Remote);
        assert_eq!(ActorMode::parse("local").unwrap(), ActorMode::Local);
        let e = ActorMode::parse("Remote").unwrap_err().to_string();
        assert!(e.contains("neither"), "{e}");
        assert_eq!(
            serde_json::to_string(&ActorMode::Remote).unwrap(),
            "\"remote\""
        );
        assert_eq!(ActorMode::default().as_str(), "local");
    }
}
