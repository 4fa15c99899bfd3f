//! Unit tests of `sweep`.

use super::*;

#[test]
fn the_front_keeps_exactly_the_undominated_points() {
    let pts = [
        (10.0, 20.0),
        (20.0, 25.0),
        (15.0, 19.0),
        (30.0, 25.0),
        (5.0, 18.0),
    ];
    assert_eq!(pareto_front(&pts), vec![0, 1, 4]);
}

#[test]
fn axes_combine_and_aliases_expand() {
    let preset = Preset::Tiny.config();
    let runs = settings(
        &["rays=256,512".into(), "fine.stepsize=0.5".into()],
        &preset,
    )
    .unwrap();
    assert_eq!(
        runs.iter().map(|r| r.0.as_str()).collect::<Vec<_>>(),
        ["rays=256,fine.stepsize=0.5", "rays=512,fine.stepsize=0.5"]
    );
    assert_eq!(
        settings(&[], &preset).unwrap().len(),
        5,
        "the default sweep"
    );
    let f = train_flags("fine_iters", "300").unwrap();
    assert_eq!(f[..2], ["--fine-iters".to_string(), "300".to_string()]);
    // Through the flag table: both stages' rays; an effect by its name; else a path.
    assert_eq!(
        train_flags("rays", "64").unwrap(),
        ["--set", "coarse.rays=64", "--set", "fine.rays=64"]
    );
    assert_eq!(
        train_flags("large_motion", "on").unwrap(),
        ["--set", "effects.large_motion=on"]
    );
    assert_eq!(
        train_flags("fine.stepsize", "0.5").unwrap(),
        ["--set", "fine.stepsize=0.5"]
    );
    assert!(settings(&["rays".into()], &preset).is_err());
}
