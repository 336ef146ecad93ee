use super::*;
use crate::rng::Rng;

/// A drive at `speed` m/s, 10 Hz, the
/// target rigidly attached by `x(t)`, 3 mm of noise per pose.
fn drive(x: impl Fn(f64) -> Se2, secs: f64, speed: f64, turns: bool, seed: u64) -> (Vec<TrajSample>, Vec<TrajSample>) {
    let mut rng = Rng::new(seed);
    let cov = Matrix3::identity() * 1e-6;
    let (mut r, mut t) = (Vec::new(), Vec::new());
    let mut p = Se2::IDENTITY;
    // The target's odometry frame is where it stood at t = 0.
    let t_origin = x(0.0);
    let mut k = 0;
    while (k as f64) * 0.1 < secs {
        let now = k as f64 * 0.1;
        let stamp = (1e9 * (100.0 + now)) as u64;
        r.push(TrajSample {
            stamp_ns: stamp,
            pose: p,
            cov,
            ok: true,
        });
        let xt = x(now);
        let tp = t_origin.inverse().compose(&p).compose(&xt);
        let tp = Se2::new(tp.x + 0.003 * rng.normal(), tp.y + 0.003 * rng.normal(), tp.theta);
        t.push(TrajSample {
            stamp_ns: stamp,
            pose: tp,
            cov,
            ok: true,
        });
        // A town: 90° turns over 4 s every 20 s, left and right in turn.
        let phase = now % 20.0;
        let side = if ((now / 20.0) as u64).is_multiple_of(2) { 1.0 } else { -1.0 };
        let w = if turns && (10.0..14.0).contains(&phase) {
            side * std::f64::consts::FRAC_PI_8
        } else {
            0.0
        };
        p = p.compose(&Se2::exp(speed * 0.1, 0.0, w * 0.1));
        k += 1;
    }
    (r, t)
}

/// Feeds the drive 0.1 s at a time, as the daemon would; the first alarm.
fn run(test: &mut SequentialTest, r: &[TrajSample], t: &[TrajSample], x0: &Se2) -> Option<ChangeAlarm> {
    let cfg = PairConfig::default();
    for n in 1..=r.len() {
        let from = n.saturating_sub(600);
        if let Some(a) = test.update(&r[from..n], &t[from..n], x0, &cfg) {
            return Some(a);
        }
    }
    None
}

fn new_test() -> SequentialTest {
    SequentialTest::new(SequentialConfig::default(), Vector3::new(0.005, 0.005, 0.01f64.to_radians()))
}

const X: Se2 = Se2 {
    x: -2.8,
    y: 0.05,
    theta: 3.127_630_7,
};

#[test]
fn quiet_without_a_change() {
    for seed in 0..4 {
        let (r, t) = drive(|_| X, 300.0, 8.0, true, seed);
        let mut test = new_test();
        assert_eq!(run(&mut test, &r, &t, &X), None, "seed {seed}");
    }
}

#[test]
fn a_quarter_degree_of_yaw_is_found_once_it_has_held_its_min_post_s() {
    let knock_at = 60.0;
    let knocked = |s: f64| {
        if s >= knock_at {
            Se2::new(X.x, X.y, X.theta + 0.25f64.to_radians())
        } else {
            X
        }
    };
    let (r, t) = drive(knocked, 120.0, 8.0, true, 11);
    let mut test = new_test();
    let a = run(&mut test, &r, &t, &X).expect("not found");
    let after = a.stamp_ns as f64 * 1e-9 - 100.0 - knock_at;
    assert!((3.0..3.6).contains(&after), "alarm {after:.2} s after the knock: {a:?}");
    assert!(a.determined[2]);
    let d = a.delta[2].to_degrees();
    assert!(
        (d - 0.25).abs() < 3.0 * a.sigma[2].to_degrees(),
        "{d} ± {}",
        a.sigma[2].to_degrees()
    );
    assert!((a.change_ns as f64 * 1e-9 - 100.0 - knock_at).abs() < 1.0, "{a:?}");
}

#[test]
fn a_lever_arm_change_is_found_in_turns_and_never_on_a_straight() {
    let knock_at = 60.0;
    let moved = |s: f64| if s >= knock_at { Se2::new(X.x + 0.05, X.y, X.theta) } else { X };
    // Straight: no pair has information on x or y.
    let (r, t) = drive(moved, 120.0, 8.0, false, 12);
    let mut test = new_test();
    assert_eq!(run(&mut test, &r, &t, &X), None);
    // A turn comes 10 s after the change.
    // Turns come 10 s and 30 s after the change (left, then right);
    // at 3 mm per pose one 90° turn is at the edge of the evidence
    // (d² 32 of 42 on the three DoF), the second settles it.
    let turn_at = 70.0;
    let (r, t) = drive(moved, 120.0, 8.0, true, 13);
    let mut test = new_test();
    let a = run(&mut test, &r, &t, &X).expect("not found");
    let after = a.stamp_ns as f64 * 1e-9 - 100.0 - turn_at;
    assert!((0.0..25.0).contains(&after), "alarm {after:.2} s after the first turn began: {a:?}");
    assert!(a.determined[0], "{a:?}");
    for i in 0..3 {
        if a.determined[i] {
            let truth = [0.05, 0.0, 0.0][i];
            assert!((a.delta[i] - truth).abs() < 3.0 * a.sigma[i], "DoF {i}: {a:?}");
        }
    }
}

/// A stand-still of 20 s and a target silent for 10 s raise nothing;
/// a knock after them is found as before.
#[test]
fn a_stand_and_a_silent_sensor_raise_nothing_and_the_test_resumes() {
    let knock_at = 110.0;
    let knocked = |s: f64| {
        if s >= knock_at {
            Se2::new(X.x, X.y, X.theta + 0.25f64.to_radians())
        } else {
            X
        }
    };
    let (mut r, mut t) = drive(knocked, 150.0, 8.0, true, 21);
    let at = |s: &TrajSample| s.stamp_ns as f64 * 1e-9 - 100.0;
    // Standing 60–80 s: every pose after 60 s moves back by what 20 s
    // of driving moved it, and the poses in between stay put.
    let stand = |v: &mut Vec<TrajSample>| {
        let i0 = v.iter().position(|s| at(s) >= 60.0).unwrap();
        let i1 = v.iter().position(|s| at(s) >= 80.0).unwrap();
        let (p0, p1) = (v[i0].pose, v[i1].pose);
        let back = p0.compose(&p1.inverse());
        for (k, s) in v.iter_mut().enumerate() {
            if k >= i0 && k < i1 {
                s.pose = p0;
            } else if k >= i1 {
                s.pose = back.compose(&s.pose);
            }
        }
    };
    stand(&mut r);
    stand(&mut t);
    // The target silent 90–100 s.
    t.retain(|s| !(90.0..100.0).contains(&at(s)));
    let mut test = new_test();
    let cfg = PairConfig::default();
    let mut first = None;
    for n in 1..=r.len() {
        let now = r[n - 1].stamp_ns;
        let from = n.saturating_sub(600);
        let tn = t.partition_point(|s| s.stamp_ns <= now);
        let tf = t.partition_point(|s| s.stamp_ns < r[from].stamp_ns);
        if let Some(a) = test.update(&r[from..n], &t[tf..tn], &X, &cfg) {
            first = Some(a);
            break;
        }
    }
    let a = first.expect("the knock after the interruptions was not found");
    let t_alarm = a.stamp_ns as f64 * 1e-9 - 100.0;
    assert!(t_alarm >= knock_at && t_alarm < knock_at + 10.0, "alarm at {t_alarm:.2} s: {a:?}");
}
