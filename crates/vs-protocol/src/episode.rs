//! Episodes: a seed and the car set it is judged on (SPEC 7).
//!
//! # Why the protocol has its own car-set type
//!
//! The protocol's car set is a *split* of the benchmark: every method is tested on the train
//! cars and on the novel cars from the same seeds. Every rollout source realises it: the
//! simulator by drawing a car model of that half of its ten (`vs_sim::cars::CarSet`), the toy
//! `SyntheticSource` of vs-fqi (which has no cars at all) by another appearance of the
//! target channels. So the type lives here, with its names, and not in vs-sim:
//!
//! * vs-protocol cannot use vs-sim's `CarSet`: the crate graph points one way (sim ->
//!   features -> dynamics -> servo -> FQI/eval), the protocol sits below the algorithms
//!   (vs-fqi) and the baselines, and the algorithms must know no simulator.
//! * vs-sim does not use this one either: the benchmark depends on no other vs-* crate (it
//!   runs alone: `sim episode --cars novel`, Python's `VecTask`) and its own `CarSet` tags
//!   its car models.
//! * A string key (`"train"`, with typed constructors) would keep the seam open to any tag
//!   but leave every source to reject a typo at run time. The enum makes an episode with an
//!   unknown car set unrepresentable; strings are parsed once, at the edges (Python, the
//!   command line), by [`CarSet`]'s `FromStr`.
//!
//! The simulator adapters (vs-experiment's `SimSource`, vs-baselines' runner) map this type
//! onto vs-sim's with an exhaustive `match`, so a new set fails to compile until it is mapped,
//! and each checks that the two types spell their names alike.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::ProtocolError;

/// Which cars an episode is judged on (SPEC 1 and 7: five train cars, five novel cars).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CarSet {
    /// The cars the dynamics data and the servo weights were learned on.
    Train,
    /// Cars never seen in training (test only).
    Novel,
}

impl CarSet {
    /// Both sets, train first (the order of every results table).
    pub const ALL: [CarSet; 2] = [CarSet::Train, CarSet::Novel];

    /// The set's name in configs, on the command line, in results and in Python: `train` or
    /// `novel`. The protocol's one spelling of them (serde and `FromStr` use it).
    pub fn name(self) -> &'static str {
        match self {
            CarSet::Train => "train",
            CarSet::Novel => "novel",
        }
    }

    /// The names of [`CarSet::ALL`], comma-separated (for error messages).
    pub fn valid_names() -> String {
        Self::ALL.map(Self::name).join(", ")
    }
}

impl std::fmt::Display for CarSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for CarSet {
    type Err = ProtocolError;

    /// `train` or `novel`, exactly (the error names both).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| ProtocolError::UnknownCarSet(s.to_string()))
    }
}

impl Serialize for CarSet {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for CarSet {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// One episode: a seed and a car set. A rollout source derives the initial state, and which
/// car of the set, from the seed alone, so the same seed gives the same initial state for
/// every car set and every method (SPEC 7).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Episode {
    pub car_set: CarSet,
    pub seed: u64,
}

impl Episode {
    pub fn new(car_set: CarSet, seed: u64) -> Self {
        Self { car_set, seed }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_serialize_and_display_alike() {
        assert_eq!("train".parse::<CarSet>().unwrap(), CarSet::Train);
        assert_eq!("novel".parse::<CarSet>().unwrap(), CarSet::Novel);
        for bad in ["Train", "moon", "", " novel"] {
            let e = bad.parse::<CarSet>().unwrap_err();
            assert!(matches!(&e, ProtocolError::UnknownCarSet(t) if t == bad));
            assert!(e.to_string().contains("valid: train, novel"), "{e}");
        }
        for c in CarSet::ALL {
            assert_eq!(c.to_string(), c.name());
            assert_eq!(c.name().parse::<CarSet>().unwrap(), c);
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(json, format!("\"{}\"", c.name()));
            assert_eq!(serde_json::from_str::<CarSet>(&json).unwrap(), c);
        }
        assert!(serde_json::from_str::<CarSet>("\"moon\"").is_err());
    }

    /// An episode serializes as it did with a string tag: `{"car_set":"novel","seed":7}`.
    #[test]
    fn an_episode_serializes_with_the_set_name() {
        let e = Episode::new(CarSet::Novel, 7);
        let json = serde_json::to_string(&e).unwrap();
        assert_eq!(json, r#"{"car_set":"novel","seed":7}"#);
        assert_eq!(serde_json::from_str::<Episode>(&json).unwrap(), e);
    }
}
