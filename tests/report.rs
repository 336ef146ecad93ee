//! `selfcal report`: the page carries every figure, and a real headless
//! browser (Debian's chromium) renders it: the screenshot shows the
//! deployed (red) and the estimated (blue) placements.

mod common;

use selfcal::calibrate::{calibrate, CalibrationConfig, Method};
use selfcal::recording::Recording;
use selfcal::sim::{simulate, SimOptions};
use std::process::Command;

fn chromium() -> Option<&'static str> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
}

/// How many pixels of the screenshot are within a few levels of `rgb`.
fn pixels_like(png_path: &std::path::Path, rgb: [u8; 3]) -> usize {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png_path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    buf[..info.buffer_size()]
        .chunks(channels)
        .filter(|p| p.len() >= 3 && (0..3).all(|i| p[i].abs_diff(rgb[i]) <= 12))
        .count()
}

#[test]
fn the_report_carries_its_figures_and_renders_in_a_browser() {
    let tmp = common::TempDir::new("report");
    let rec_dir = tmp.path().join("drive");
    simulate(
        &SimOptions {
            duration_s: 30.0,
            ..SimOptions::default()
        },
        &rec_dir,
    )
    .unwrap();
    let rec = Recording::open(&rec_dir).unwrap();
    let cfg = CalibrationConfig::default();
    let results = calibrate(&rec, &cfg, Method::Full, &|_| {}).unwrap();
    let result = tmp.path().join("r.json");
    std::fs::write(&result, serde_json::to_string(&results[0]).unwrap()).unwrap();
    let html = selfcal::report::report(&rec, &result, None, &cfg, &|_| {}).unwrap();
    for needle in [
        "front → rear",
        "Scans placed with the deployed extrinsic",
        "Scans placed with the estimated extrinsic",
        "Trajectories",
        "Hand-eye residual",
        "determined",
    ] {
        assert!(html.contains(needle), "no {needle:?} in the report");
    }
    assert_eq!(html.matches("<svg").count(), 4);
    assert!(html.matches("h0").count() > 2000, "too few dots drawn");

    let Some(browser) = chromium() else {
        assert!(
            std::env::var_os("SELFCAL_REQUIRE_BROWSER").is_none(),
            "chromium is required here (apt-get install chromium)"
        );
        eprintln!("skipped the browser check: no chromium (apt-get install chromium)");
        return;
    };
    let page = tmp.path().join("report.html");
    std::fs::write(&page, &html).unwrap();
    let shot = tmp.path().join("shot.png");
    let profile = tmp.path().join("profile");
    let out = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--window-size=1280,1400",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(shot.exists(), "no screenshot: {}", String::from_utf8_lossy(&out.stderr));
    // The maps are drawn: red (deployed) and blue (estimated) dots.
    let (red, blue) = (pixels_like(&shot, [214, 39, 40]), pixels_like(&shot, [31, 119, 180]));
    assert!(
        red > 2000 && blue > 2000,
        "red {red}, blue {blue} pixels: the figures did not render"
    );
}
