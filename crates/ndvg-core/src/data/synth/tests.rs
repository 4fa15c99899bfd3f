//! Unit tests of `synth`.

use super::*;

#[test]
fn a_ray_through_a_ball_sees_it_lit_and_a_miss_sees_nothing() {
    let b = [Ball {
        centre: Vec3::ZERO,
        radius: 0.5,
        albedo: Vec3::ONE,
        specular: 0.0,
        shininess: 1.0,
    }];
    let lit = trace(
        &b,
        false,
        Vec3::new(0.0, 0.0, 4.0),
        Vec3::new(0.0, 0.0, -1.0),
    )
    .expect("a hit");
    // Lambert at the top of the ball: 0.3 + 0.7 * n.l with n = +z.
    let l = Vec3::new(0.35, -0.45, 0.82).normalize();
    assert!((lit.x - (0.3 + 0.7 * l.z)).abs() < 1e-5);
    assert!(trace(
        &b,
        false,
        Vec3::new(0.0, 0.6, 4.0),
        Vec3::new(0.0, 0.0, -1.0)
    )
    .is_none());
    // With the floor, the miss lands on it.
    let on_floor = trace(
        &b,
        true,
        Vec3::new(0.0, 0.6, 4.0),
        Vec3::new(0.0, 0.0, -1.0),
    )
    .expect("the floor");
    assert!((on_floor - floor_colour(0.0, 0.6)).length() < 1e-6);
}

#[test]
fn kinds_move_only_as_their_truth_says() {
    for kind in SynthKind::ALL {
        let (a, b) = (balls(kind, 0.0, 1.0), balls(kind, 0.5, 1.0));
        let moved = a.len() != b.len()
            || a.iter()
                .zip(&b)
                .any(|(x, y)| x.centre.distance(y.centre) > 1e-6);
        assert_eq!(moved, kind.truth().motion, "{kind:?}");
    }
}

#[test]
fn a_motion_scale_moves_each_ball_that_much_further_from_its_start() {
    for kind in SynthKind::ALL {
        let (start, full, half) = (
            balls(kind, 0.0, 1.0),
            balls(kind, 0.7, 1.0),
            balls(kind, 0.7, 0.5),
        );
        assert_eq!(full.len(), half.len());
        for ((s, f), h) in start.iter().zip(&full).zip(&half) {
            assert!(
                (h.centre - (s.centre + 0.5 * (f.centre - s.centre))).length() < 1e-6,
                "{kind:?}"
            );
        }
    }
}
