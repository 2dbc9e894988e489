//! The imitation method (issue 35, deliverable 3): the inverse-optimal-control fit recovers a
//! known theta, DAgger rounds count their trajectories, bad inputs are typed errors.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vs_dynamics::servo::{servo_action, sym4_index, BoxMode, ChannelTerms, Theta};
use vs_fqi::imitate::{
    fit_theta, relative_action_error, run, Actor, FirstActor, ImitateParams, LabelledState,
    ServoTeacher, TeacherSource,
};
use vs_fqi::rollout::{PolicySpec, SyntheticParams, SyntheticSource};
use vs_fqi::FqiError;
use vs_protocol::{CarSet, Episode, InputError, Progress};

/// Terms of a random state: J (m x 4) and z, with |y| = m.
fn random_terms(rng: &mut ChaCha8Rng, n_cl: usize, scale: f64) -> Vec<ChannelTerms> {
    let m = 6;
    (0..n_cl)
        .map(|_| {
            let j: Vec<[f64; 4]> = (0..m)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let z: Vec<f64> = (0..m)
                .map(|_| scale * rng.random_range(-1.0..1.0))
                .collect();
            let mut t = ChannelTerms::default();
            for r in 0..m {
                t.zz += z[r] * z[r] / m as f64;
                for a in 0..4 {
                    t.jz[a] += j[r][a] * z[r] / m as f64;
                    for b in a..4 {
                        t.jj[sym4_index(a, b)] += j[r][a] * j[r][b] / m as f64;
                    }
                }
            }
            t
        })
        .collect()
}

/// A theta with mean(w) = 1, some weights 0, distinct lambdas.
fn known_theta(n_cl: usize) -> Theta {
    let mut w: Vec<f64> = (0..n_cl).map(|k| [0.0, 0.5, 2.0, 1.0][k % 4]).collect();
    let s: f64 = w.iter().sum::<f64>() / n_cl as f64;
    w.iter_mut().for_each(|x| *x /= s);
    Theta {
        w,
        lambda: [0.3, 0.05, 0.8, 0.2],
    }
}

fn labelled(states: &[Vec<ChannelTerms>], theta: &Theta, mode: BoxMode) -> Vec<LabelledState> {
    states
        .iter()
        .map(|terms| LabelledState {
            teacher: servo_action(terms, &theta.w, &theta.lambda, mode).unwrap(),
            terms: terms.clone(),
        })
        .collect()
}

/// `n` random states of `n_cl` = 8 clusters (error scale `scale`, rng seed `seed`) labelled in
/// clip mode by [`known_theta`]; the known theta, the labelled states and `n_cl`.
fn known_labels(seed: u64, n: usize, scale: f64) -> (Theta, Vec<LabelledState>, usize) {
    let n_cl = 8;
    let truth = known_theta(n_cl);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let states: Vec<_> = (0..n)
        .map(|_| random_terms(&mut rng, n_cl, scale))
        .collect();
    let data = labelled(&states, &truth, BoxMode::Clip);
    (truth, data, n_cl)
}

#[test]
fn the_fit_recovers_a_known_theta_from_its_servo_actions() {
    // Small errors: no action reaches the box, the clip mode is the plain servo.
    let (truth, data, n_cl) = known_labels(7, 60, 0.1);
    assert!(data.iter().all(|s| s.teacher.iter().all(|x| x.abs() < 1.0)));
    let fit = fit_theta(&data, &Theta::ones(n_cl), 0.0, BoxMode::Clip, 3).unwrap();
    assert!(fit.residual < 1e-5, "residual {}", fit.residual);
    assert!(
        fit.residual_theta0 > 0.05,
        "theta = 1 {}",
        fit.residual_theta0
    );
    for (a, b) in fit.theta.to_vec().iter().zip(truth.to_vec()) {
        assert!((a - b).abs() < 1e-4, "{:?} vs {:?}", fit.theta, truth);
    }
    // A small pull toward theta = 1 moves it only a little.
    let pulled = fit_theta(&data, &Theta::ones(n_cl), 1e-3, BoxMode::Clip, 3).unwrap();
    assert!(pulled.residual < 0.05, "{}", pulled.residual);
}

#[test]
fn saturated_teacher_actions_are_reproduced_in_clip_mode() {
    // Large errors: many actions clip.
    let (truth, data, n_cl) = known_labels(11, 80, 8.0);
    let fit = fit_theta(&data, &Theta::ones(n_cl), 0.0, BoxMode::Clip, 6).unwrap();
    assert!(fit.saturated_share > 0.05, "{}", fit.saturated_share);
    assert!(fit.residual < 0.02, "residual {}", fit.residual);
    assert!(fit.residual < fit.residual_theta0);
    assert!(
        relative_action_error(&data, &truth, BoxMode::Clip).unwrap() < 1e-12,
        "the truth reproduces itself"
    );
}

fn toy() -> SyntheticSource {
    SyntheticSource::new(SyntheticParams::default()).unwrap()
}

#[test]
fn dagger_rounds_count_their_trajectories_and_approach_the_teacher() {
    let mut src = toy();
    // The teacher: the servo that weighs the target channels only (the toy's right answer).
    let teacher = PolicySpec::Servo {
        theta: Theta {
            w: vec![2.0, 2.0, 0.0, 0.0],
            lambda: [0.1; 4],
        },
        mode: BoxMode::Clip,
    };
    let mut ts = ServoTeacher {
        source: &mut src,
        teacher: teacher.clone(),
    };
    for (first, rounds, per) in [(FirstActor::Teacher, 3, 7), (FirstActor::Student, 2, 5)] {
        let p = ImitateParams {
            rounds,
            rollouts_per_round: per,
            reg: 1e-4,
            first,
            ..ImitateParams::default()
        };
        let r = run(&mut ts, &p, Progress::Hidden).unwrap();
        assert_eq!(r.training_trajectories, rounds * per);
        assert_eq!(
            r.selection_trajectories,
            (rounds + 1) * p.validation_episodes
        );
        assert_eq!(r.rounds.len(), rounds);
        assert_eq!(
            r.rounds[0].actor,
            if first == FirstActor::Teacher {
                "teacher"
            } else {
                "student"
            }
        );
        assert!(r.rounds[1..].iter().all(|x| x.actor == "student"));
        // Aggregation: each round's fit sees every state so far.
        let mut total = 0;
        for x in &r.rounds {
            total += x.new_states;
            assert_eq!(x.fit.states, total);
        }
        let last = &r.rounds.last().unwrap().fit;
        assert!(last.residual < 0.05, "residual {}", last.residual);
        assert!(last.residual < last.residual_theta0);
        let w = &r.rounds.last().unwrap().fit.theta.w;
        assert!(w[0] + w[1] > 10.0 * (w[2] + w[3]), "{w:?}");
    }
    // Each round flies its own episodes: one labelled rollout per episode.
    let eps: Vec<Episode> = (0..3).map(|s| Episode::new(CarSet::Train, s)).collect();
    let flown = ts.labelled_rollouts(&Actor::Teacher, &eps).unwrap();
    assert_eq!(flown.len(), 3);
    assert!(flown
        .iter()
        .all(|f| f.states.len() == f.steps && f.steps > 0));
}

#[test]
fn bad_inputs_are_typed_errors() {
    let n_cl = 3;
    let ones = Theta::ones(n_cl);
    assert!(matches!(
        fit_theta(&[], &ones, 0.1, BoxMode::Clip, 2),
        Err(FqiError::Input(InputError::Empty(_)))
    ));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let good = LabelledState {
        terms: random_terms(&mut rng, n_cl, 0.1),
        teacher: [0.1, 0.0, -0.2, 0.0],
    };
    let short = LabelledState {
        terms: good.terms[..2].to_vec(),
        ..good.clone()
    };
    assert!(matches!(
        fit_theta(&[good.clone(), short], &ones, 0.1, BoxMode::Clip, 2),
        Err(FqiError::Input(InputError::Shape { .. }))
    ));
    let mut nan = good.clone();
    nan.teacher[2] = f64::NAN;
    assert!(matches!(
        fit_theta(&[nan], &ones, 0.1, BoxMode::Clip, 2),
        Err(FqiError::Input(InputError::NonFinite { .. }))
    ));
    let mut inf = good.clone();
    inf.terms[1].jj[0] = f64::INFINITY;
    assert!(matches!(
        fit_theta(&[inf], &ones, 0.1, BoxMode::Clip, 2),
        Err(FqiError::Input(InputError::NonFinite { .. }))
    ));
    for (reg, passes) in [(-1.0, 2), (f64::NAN, 2), (0.1, 0)] {
        assert!(matches!(
            fit_theta(
                std::slice::from_ref(&good),
                &ones,
                reg,
                BoxMode::Clip,
                passes
            ),
            Err(FqiError::Input(InputError::InvalidParam { .. }))
        ));
    }
    let mut scaled = ones.clone();
    scaled.w[0] = 5.0;
    assert!(matches!(
        fit_theta(std::slice::from_ref(&good), &scaled, 0.1, BoxMode::Clip, 2),
        Err(FqiError::Input(InputError::InvalidParam { .. }))
    ));
    let mut neg = ones.clone();
    neg.lambda[0] = -1.0;
    assert!(matches!(
        fit_theta(std::slice::from_ref(&good), &neg, 0.1, BoxMode::Clip, 2),
        Err(FqiError::Theta(_))
    ));
    for bad in [
        ImitateParams {
            rounds: 0,
            ..ImitateParams::default()
        },
        ImitateParams {
            rollouts_per_round: 0,
            ..ImitateParams::default()
        },
        ImitateParams {
            rollouts_per_round: 1001,
            ..ImitateParams::default()
        },
        ImitateParams {
            reg: f64::INFINITY,
            ..ImitateParams::default()
        },
        ImitateParams {
            validation_episodes: 0,
            ..ImitateParams::default()
        },
    ] {
        assert!(matches!(
            bad.validate(),
            Err(FqiError::Input(InputError::InvalidParam { .. }))
        ));
        let mut src = toy();
        let mut ts = ServoTeacher {
            source: &mut src,
            teacher: PolicySpec::Zero,
        };
        assert!(run(&mut ts, &bad, Progress::Hidden).is_err());
    }
}
