//! The `[imitate]` table (issue 35): its keys parse, bad values are config errors naming the
//! key, and `imitate` is a method of `--methods`.

mod common;

use common::{config, refused};
use vs_baselines::Variant;
use vs_experiment::config::{Method, RunConfig};
use vs_fqi::imitate::FirstActor;

#[test]
fn imitate_keys_parse_and_bad_values_name_the_key() {
    let base = RunConfig::default();
    let cfg = config(
        "methods = [\"unweighted\", \"imitate\"]\n[imitate]\nrounds = 4\nrollouts_per_round = 15\nreg = 0.5\nfirst = \"student\"\nteacher = \"pbvs-next-pose\"\nteacher_gain = 0.8\n",
    );
    cfg.validate().unwrap();
    assert_eq!(cfg.methods, vec![Method::Unweighted, Method::Imitate]);
    let im = &cfg.imitate;
    assert_eq!((im.params.rounds, im.params.rollouts_per_round), (4, 15));
    assert_eq!(im.params.reg, 0.5);
    assert_eq!(im.params.first, FirstActor::Student);
    assert_eq!((im.teacher, im.teacher_gain), (Variant::PbvsNextPose, 0.8));
    // The defaults: IBVS on the ground-truth box at the baselines' gain.
    assert_eq!(base.imitate.teacher, Variant::IbvsBbox);
    assert_eq!(base.imitate.teacher_gain, 1.30);
    assert_eq!("imitate".parse::<Method>(), Ok(Method::Imitate));
    assert!(RunConfig::from_toml("[imitate]\nepochs = 3\n").is_err());
    assert!(RunConfig::from_toml("[imitate]\nteacher = \"oracle\"\n").is_err());
    for (key, toml) in [
        ("imitate.rounds", "[imitate]\nrounds = 0\n"),
        (
            "imitate.rollouts_per_round",
            "[imitate]\nrollouts_per_round = 1001\n",
        ),
        ("imitate.reg", "[imitate]\nreg = -1.0\n"),
        ("imitate.passes", "[imitate]\npasses = 0\n"),
        (
            "imitate.validation_episodes",
            "[imitate]\nvalidation_episodes = 0\n",
        ),
        ("imitate.teacher", "[imitate]\nteacher = \"zero\"\n"),
        ("imitate.teacher_gain", "[imitate]\nteacher_gain = 0.0\n"),
        (
            "imitate.residual_episodes",
            "[imitate]\nresidual_episodes = 5000\n",
        ),
    ] {
        refused(toml, key);
    }
}
