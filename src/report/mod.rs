//! `selfcal report`: one self-contained HTML page of a calibration, its
//! figures plain SVG. Per pair: the estimate with its σ against the
//! deployed value and what the data determined; both sensors' scans placed
//! with the deployed and with the estimated extrinsic (a wrong one shows
//! as doubled walls); the trajectories; each motion pair's hand-eye
//! residual over the drive under both.

pub mod svg;

use crate::calibrate::{nominal_ground, planar_of, run_sensors, CalibrationConfig, SensorData};
use crate::error::{Error, Result};
use crate::export::{read_result_details, Pair};
use crate::geometry::{wrap_angle, PoseDeg, Se2};
use crate::handeye::pairs::{motion_pairs, pose_at};
use crate::recording::Recording;
use std::fmt::Write as _;
use std::path::Path;
use svg::{esc, Frame};

const DEPLOYED: &str = "#d62728";
const ESTIMATED: &str = "#1f77b4";
const REFERENCE: &str = "#a0a0a0";

/// The report of `result` (a `calibrate` result file) on `rec`, as HTML;
/// with `store`, a daemon's calibration store, its versions and counters too.
pub fn report(
    rec: &Recording,
    result: &Path,
    store: Option<&Path>,
    cfg: &CalibrationConfig,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<String> {
    let pairs = read_result_details(result)?;
    let runs = run_sensors(rec, cfg, false, progress)?;
    let mut html = page_head(rec, result);
    for (p, det) in &pairs {
        let index = |name: &str| {
            rec.meta
                .sensor_index(name)
                .ok_or_else(|| Error::Input(format!("{}: sensor {name:?} is not in the recording", result.display())))
        };
        let (ri, ti) = (index(&p.parent)?, index(&p.child)?);
        let deployed = p.deployed.unwrap_or_else(|| {
            PoseDeg::from_iso(&(rec.meta.sensors[ri].nominal.to_iso().inverse() * rec.meta.sensors[ti].nominal.to_iso()))
        });
        html += &pair_section(
            p,
            det,
            &deployed,
            (&runs[ri], &runs[ti]),
            (&rec.meta.sensors[ri].nominal, &rec.meta.sensors[ti].nominal),
            cfg,
        );
    }
    if let Some(dir) = store {
        html += &store_section(dir)?;
    }
    html += "</body></html>\n";
    Ok(html)
}

fn page_head(rec: &Recording, result: &Path) -> String {
    format!(
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>selfcal report</title><style>body{{font-family:sans-serif;margin:24px;max-width:1240px}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}.no{{color:#b00}}svg{{margin:6px 6px 0 0}}</style></head><body><h1>selfcal report</h1><p>Recording <code>{}</code> ({} sensors, reference <b>{}</b>); result <code>{}</code>.</p>",
        esc(&rec.dir.display().to_string()),
        rec.meta.sensors.len(),
        esc(&rec.meta.reference),
        esc(&result.display().to_string())
    )
}

/// One pair: the table, the two maps, the trajectories, the residuals.
fn pair_section(
    p: &Pair,
    det: &serde_json::Value,
    deployed: &PoseDeg,
    (r, t): (&SensorData, &SensorData),
    (nr, nt): (&PoseDeg, &PoseDeg),
    cfg: &CalibrationConfig,
) -> String {
    let ground = |d: &SensorData, nominal: &PoseDeg| d.ground().unwrap_or_else(|| nominal_ground(nominal));
    let (gr, gt) = (ground(r, nr), ground(t, nt));
    let x_est = planar_of(&p.extrinsic.to_iso(), &gr, &gt);
    let x_dep = planar_of(&deployed.to_iso(), &gr, &gt);
    let mut s = format!(
        "<h2>{} → {}: <span{}>{}</span></h2>",
        esc(&p.parent),
        esc(&p.child),
        if p.status == "converged" { "" } else { " class=\"no\"" },
        esc(&p.status)
    );
    s += &estimate_table(p, deployed, det);
    s += "<div>";
    s += &map(r, t, &x_dep, "placed with the deployed extrinsic", DEPLOYED);
    s += &map(r, t, &x_est, "placed with the estimated extrinsic", ESTIMATED);
    s += "</div><div>";
    s += &trajectories(r, t, &x_est);
    s += &residuals(r, t, &[(x_dep, "deployed", DEPLOYED), (x_est, "estimated", ESTIMATED)], cfg);
    s += "</div>";
    s
}

fn estimate_table(p: &Pair, deployed: &PoseDeg, det: &serde_json::Value) -> String {
    let v = |q: &PoseDeg| [q.x, q.y, q.z, q.roll_deg, q.pitch_deg, q.yaw_deg];
    let (e, sd, d) = (v(&p.extrinsic), v(&p.std), v(deployed));
    let mut s = String::from("<table><tr><th>DoF</th><th>estimate</th><th>σ</th><th>deployed</th><th>change</th><th>determined</th></tr>");
    for (i, name) in ["x (m)", "y (m)", "z (m)", "roll (°)", "pitch (°)", "yaw (°)"].iter().enumerate() {
        let change = if i >= 3 {
            wrap_angle((e[i] - d[i]).to_radians()).to_degrees()
        } else {
            e[i] - d[i]
        };
        let _ = write!(
            s,
            "<tr><td>{name}</td><td>{:.4}</td><td>{:.4}</td><td>{:.4}</td><td>{:+.4}</td><td{}>{}</td></tr>",
            e[i],
            sd[i],
            d[i],
            change,
            if p.determined[i] { "" } else { " class=\"no\"" },
            if p.determined[i] { "yes" } else { "no: the deployed value is kept" }
        );
    }
    s += "</table>";
    if let Some(x) = det.get("excitation").filter(|x| x.is_object()) {
        let num = |k: &str| x.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
        let flags: Vec<bool> = x
            .get("observable")
            .and_then(|o| o.as_array())
            .map_or(vec![], |a| a.iter().map(|b| b.as_bool().unwrap_or(false)).collect());
        let _ = write!(
            s,
            "<p>Excitation: yaw spread {:.1}°, {} left and {} right turns; the motion alone determined x {}, y {}, yaw {}. Motion pairs: {}.</p>",
            num("yaw_spread_deg"),
            num("left_turns"),
            num("right_turns"),
            yes(flags.first()),
            yes(flags.get(1)),
            yes(flags.get(2)),
            det.get("pairs").and_then(|p| p.get("pairs")).and_then(|v| v.as_u64()).unwrap_or(0)
        );
    } else {
        s += "<p>Excitation: none recorded (too few motion pairs).</p>";
    }
    s
}

fn yes(b: Option<&bool>) -> &'static str {
    if b.copied().unwrap_or(false) {
        "yes"
    } else {
        "no"
    }
}

/// The BEV points of the kept scans of both sensors in the reference's
/// odometry frame, the target's placed by `x` (planar, between levelled
/// frames) on the reference's pose at its stamp; thinned to one point per
/// 0.3 m cell per sensor.
fn placed(r: &SensorData, t: &SensorData, x: &Se2) -> [Points; 2] {
    let thin = |pts: &mut dyn Iterator<Item = nalgebra::Vector2<f64>>| {
        let mut seen = rustc_hash::FxHashSet::default();
        pts.filter(|p| seen.insert(((p.x / 0.3).floor() as i64, (p.y / 0.3).floor() as i64)))
            .map(|p| (p.x, p.y))
            .take(40_000)
            .collect::<Vec<_>>()
    };
    let rp = thin(&mut r.scans.iter().flat_map(|s| s.points.iter().map(move |p| s.scan_pose.apply(p))));
    let tp = thin(
        &mut t
            .scans
            .iter()
            .filter_map(|s| pose_at(&r.traj, s.stamp_ns).map(|w| (s, w.compose(x).compose(&s.pose.inverse().compose(&s.scan_pose)))))
            .flat_map(|(s, w)| s.points.iter().map(move |p| w.apply(p))),
    );
    [rp, tp]
}

/// Points of a figure in data units.
type Points = Vec<(f64, f64)>;

fn map(r: &SensorData, t: &SensorData, x: &Se2, title: &str, color: &str) -> String {
    let [rp, tp] = placed(r, t, x);
    let f = Frame::around(rp.iter().chain(&tp).copied(), 600.0, 520.0, true);
    let mut s = f.open(&format!("Scans {title}"), "x (m)", "y (m)");
    // The target's dots inside the reference's: where the extrinsic is
    // right they sit on grey, where it is wrong beside it.
    s += &f.dots(&rp, REFERENCE, 2.6);
    s += &f.dots(&tp, color, 1.2);
    s += &f.legend(&[(REFERENCE, "reference"), (color, "target")]);
    s + "</svg>"
}

fn trajectories(r: &SensorData, t: &SensorData, x: &Se2) -> String {
    let path = |d: &SensorData| d.traj.iter().map(|s| (s.pose.x, s.pose.y)).collect::<Vec<_>>();
    let rp = path(r);
    // The target's own odometry, started where the reference and the
    // estimate put it: the two lines part where either track drifts.
    let tp: Vec<(f64, f64)> = match (t.traj.first(), t.traj.first().and_then(|s| pose_at(&r.traj, s.stamp_ns))) {
        (Some(t0), Some(w0)) => {
            let anchor = w0.compose(x).compose(&t0.pose.inverse());
            t.traj.iter().map(|s| anchor.compose(&s.pose)).map(|p| (p.x, p.y)).collect()
        }
        _ => Vec::new(),
    };
    let f = Frame::around(rp.iter().chain(&tp).copied(), 600.0, 520.0, true);
    let mut s = f.open("Trajectories (each sensor's own odometry)", "x (m)", "y (m)");
    s += &f.line(&rp, REFERENCE, 4.0);
    s += &f.line(&tp, ESTIMATED, 1.2);
    s += &f.legend(&[(REFERENCE, "reference"), (ESTIMATED, "target, from the estimate at its first scan")]);
    s + "</svg>"
}

/// |A·X − X·B| of every motion pair over the drive (cm), under each X.
fn residuals(r: &SensorData, t: &SensorData, xs: &[(Se2, &str, &str)], cfg: &CalibrationConfig) -> String {
    let lever = xs.first().map_or(0.0, |(x, _, _)| x.t().norm());
    let (pairs, _) = motion_pairs(&r.traj, &t.traj, lever, &cfg.pairs);
    let t0 = r.traj.first().map_or(0, |s| s.stamp_ns);
    let series: Vec<Vec<(f64, f64)>> = xs
        .iter()
        .map(|(x, _, _)| {
            pairs
                .iter()
                .map(|p| {
                    let e = x.compose(&p.b).inverse().compose(&p.a.compose(x));
                    ((p.t0_ns.saturating_sub(t0)) as f64 * 1e-9, e.t().norm() * 100.0)
                })
                .collect()
        })
        .collect();
    let f = Frame::around(series.iter().flatten().copied().chain([(0.0, 0.0)]), 600.0, 520.0, false);
    let mut s = f.open(
        &format!("Hand-eye residual of the {} motion pairs", pairs.len()),
        "time (s)",
        "|A·X − X·B| (cm)",
    );
    let mut legend = Vec::new();
    for ((_, label, color), pts) in xs.iter().zip(&series) {
        s += &f.dots(pts, color, 3.0);
        legend.push((*color, *label));
    }
    s += &f.legend(&legend);
    s + "</svg>"
}

/// A daemon's store: every version with its reason and each sensor's
/// extrinsic, how the targets' x, y and yaw moved across them, and each
/// pair's counters and latest estimate from `state.json`.
fn store_section(dir: &Path) -> Result<String> {
    let store = crate::store::Store::open(dir)?;
    let versions = store.list()?;
    let mut s = format!("<h2>Calibration store <code>{}</code></h2>", esc(&dir.display().to_string()));
    if versions.is_empty() {
        return Ok(s + "<p>No version written yet.</p>");
    }
    s += "<table><tr><th>version</th><th>written (UTC)</th><th>why</th><th>sensor: x y z (m), roll pitch yaw (°)</th></tr>";
    for v in &versions {
        let poses: Vec<String> = v
            .sensors
            .iter()
            .map(|(n, p)| {
                format!(
                    "{}: {:.3} {:.3} {:.3}, {:.3} {:.3} {:.3}",
                    esc(n),
                    p.x,
                    p.y,
                    p.z,
                    p.roll_deg,
                    p.pitch_deg,
                    p.yaw_deg
                )
            })
            .collect();
        let _ = write!(
            s,
            "<tr><td>v{}</td><td>{}</td><td style=\"text-align:left\">{}</td><td style=\"text-align:left\">{}</td></tr>",
            v.version,
            utc(v.created_unix_s),
            esc(&v.reason),
            poses.join("<br>")
        );
    }
    s += "</table><div>";
    let targets: Vec<&String> = versions[0].sensors.keys().filter(|n| **n != versions[0].reference).collect();
    for (k, label) in [(0, "x (m)"), (1, "y (m)"), (2, "yaw (°)")] {
        let series: Vec<(&String, Vec<(f64, f64)>)> = targets
            .iter()
            .map(|n| {
                let mut pts: Vec<(f64, f64)> = versions
                    .iter()
                    .filter_map(|v| v.sensors.get(*n).map(|p| (v.version as f64, [p.x, p.y, p.yaw_deg][k])))
                    .collect();
                // Yaw near ±180° drawn continuous, not wrapped.
                if k == 2 {
                    for i in 1..pts.len() {
                        pts[i].1 = pts[i - 1].1 + wrap_angle((pts[i].1 - pts[i - 1].1).to_radians()).to_degrees();
                    }
                }
                (*n, pts)
            })
            .collect();
        let f = Frame::around(series.iter().flat_map(|(_, p)| p.iter().copied()), 400.0, 300.0, false);
        let mut fig = f.open(&format!("Deployed {label} by version"), "version", label);
        let colors = [ESTIMATED, DEPLOYED, "#2ca02c", "#9467bd"];
        let mut legend = Vec::new();
        for (i, (n, pts)) in series.iter().enumerate() {
            let c = colors[i % colors.len()];
            fig += &f.line(pts, c, 1.5);
            fig += &f.dots(pts, c, 6.0);
            legend.push((c, n.as_str()));
        }
        fig += &f.legend(&legend);
        s += &(fig + "</svg>");
    }
    s += "</div>";
    if let Some(state) = crate::daemon::read_state(dir)? {
        s += "<table><tr><th>pair</th><th>decisions</th><th>refits</th><th>alerts</th><th>would apply (shadow)</th><th>suspect</th><th>latest estimate</th></tr>";
        for (name, p) in &state.pairs {
            let est = p.estimate.map_or("none".to_string(), |e| {
                format!(
                    "{:.3} {:.3} {:.3} m, {:.3} {:.3} {:.3}° ({:?})",
                    e.pose.x, e.pose.y, e.pose.z, e.pose.roll_deg, e.pose.pitch_deg, e.pose.yaw_deg, e.status
                )
            });
            let _ = write!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td style=\"text-align:left\">{}</td></tr>",
                esc(name),
                p.decisions,
                p.refinements,
                p.alerts,
                p.would_apply,
                p.suspect,
                esc(&est)
            );
        }
        s += "</table>";
    }
    Ok(s)
}

/// "YYYY-MM-DD hh:mm:ss" of a Unix time (proleptic Gregorian, UTC).
fn utc(t: u64) -> String {
    let (days, secs) = ((t / 86_400) as i64, t % 86_400);
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}", secs / 3600, secs / 60 % 60, secs % 60)
}

#[cfg(test)]
mod tests {
    #[test]
    fn unix_times_read_as_utc() {
        assert_eq!(super::utc(0), "1970-01-01 00:00:00");
        assert_eq!(super::utc(1_766_400_000), "2025-12-22 10:40:00");
        assert_eq!(super::utc(951_782_400), "2000-02-29 00:00:00");
    }
}
