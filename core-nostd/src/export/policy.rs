//! The float policy file (`.bexf`): the f32 actor a weights file was quantised from, for
//! side-by-side runs (`firmware-sim --compare`) on a machine without the trainer or libtorch.
//!
//! `bex export --out x.bexq` writes it beside the weights file as `x.bexf` ([`float_policy_path`]).
//! It has the weights file's frame (see [`crate::weights`]) with magic `b"BEXF"` and its own
//! version, around a postcard payload of [`FloatPolicy`]. It never goes to the robot.

use super::action::ActionMap;
use super::float::FloatActor;
use crate::weights::{FormatError, unframe};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::string::String;
use std::vec::Vec;

/// The file magic, "BEX Float".
pub const FLOAT_MAGIC: [u8; 4] = *b"BEXF";
/// The float policy format version this build reads and writes.
pub const FLOAT_FORMAT_VERSION: u16 = 1;

/// A deterministic float policy: `actions.deterministic(actor, obs)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FloatPolicy {
    /// The Gymnasium id the actor was trained on.
    pub task: String,
    /// The trained actor.
    pub actor: FloatActor,
    /// Its map onto the task's action bounds (the values the weights file stores).
    pub actions: ActionMap,
}

impl FloatPolicy {
    /// The framed file.
    pub fn to_bytes(&self) -> Vec<u8> {
        // Serialising into a Vec cannot fail: every field is a number, a string or a Vec of them.
        let payload = postcard::to_allocvec(self).unwrap_or_default();
        super::frame(FLOAT_MAGIC, FLOAT_FORMAT_VERSION, &payload)
    }

    /// Reads a float policy file; every shape must agree and every value be finite.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, FormatError> {
        let (payload, _) = unframe(
            bytes,
            FLOAT_MAGIC,
            FLOAT_FORMAT_VERSION..=FLOAT_FORMAT_VERSION,
        )?;
        let policy: Self = postcard::from_bytes(payload).map_err(|_| FormatError::Malformed)?;
        let inconsistent = |what| FormatError::Inconsistent { what };
        let actor = &policy.actor;
        for layer in actor
            .trunk
            .layers
            .iter()
            .chain([&actor.mean, &actor.log_std])
        {
            layer
                .check("actor layer")
                .map_err(|_| inconsistent("actor layer"))?;
        }
        let chained = actor
            .trunk
            .layers
            .windows(2)
            .all(|w| w[0].out_dim == w[1].in_dim);
        let features = actor.trunk.layers.last().map(|l| l.out_dim);
        let heads = features.is_none_or(|f| f == actor.mean.in_dim && f == actor.log_std.in_dim);
        if !chained || !heads || actor.mean.in_dim != actor.log_std.in_dim {
            return Err(inconsistent("actor layer widths"));
        }
        let a = actor.mean.out_dim;
        if actor.log_std.out_dim != a
            || policy.actions.scale.len() != a
            || policy.actions.bias.len() != a
        {
            return Err(inconsistent("action dimension"));
        }
        if !policy
            .actions
            .scale
            .iter()
            .chain(&policy.actions.bias)
            .all(|v| v.is_finite())
        {
            return Err(inconsistent("action scale or bias"));
        }
        Ok(policy)
    }

    /// The policy's action for `obs`, in task units.
    pub fn act(&self, obs: &[f32]) -> Vec<f32> {
        self.actions.deterministic(&self.actor, obs)
    }
}

/// Where the float policy of the weights file `model` lives: the same name with extension `bexf`.
pub fn float_policy_path(model: &Path) -> PathBuf {
    model.with_extension("bexf")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn policy() -> FloatPolicy {
        let mut rng = Rng::new(5);
        FloatPolicy {
            task: "Hopper-v4".into(),
            actor: FloatActor::random(11, &[16, 8], 3, &mut rng),
            actions: ActionMap::from_bounds(&[-1.0; 3], &[1.0; 3]),
        }
    }

    #[test]
    fn a_float_policy_round_trips_bit_for_bit() {
        let policy = policy();
        let bytes = policy.to_bytes();
        assert_eq!(&bytes[..4], b"BEXF");
        assert_eq!(FloatPolicy::from_bytes(&bytes).unwrap(), policy);
    }

    #[test]
    fn a_weights_file_is_not_a_float_policy() {
        let mut bytes = policy().to_bytes();
        bytes[..4].copy_from_slice(b"BEXQ");
        assert_eq!(FloatPolicy::from_bytes(&bytes), Err(FormatError::BadMagic));
    }

    #[test]
    fn a_flipped_bit_is_a_crc_mismatch() {
        let mut bytes = policy().to_bytes();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        assert!(matches!(
            FloatPolicy::from_bytes(&bytes),
            Err(FormatError::CrcMismatch { .. })
        ));
    }

    #[test]
    fn a_mismatched_action_map_is_inconsistent() {
        let mut policy = policy();
        policy.actions.bias.pop();
        assert_eq!(
            FloatPolicy::from_bytes(&policy.to_bytes()),
            Err(FormatError::Inconsistent {
                what: "action dimension"
            })
        );
    }

    #[test]
    fn the_float_policy_sits_beside_the_weights_file() {
        assert_eq!(
            float_policy_path(Path::new("out/hopper.bexq")),
            Path::new("out/hopper.bexf")
        );
    }
}
