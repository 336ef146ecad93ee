//! `selfcal import bag`: the PointCloud2 topics of a ROS bag into a
//! recording, each sensor's deployed extrinsic chained from `/tf_static`
//! (cloud frame → base frame). Two passes over the bag, both streaming: a
//! survey (topics, frames, transforms, counts), then the scans.

pub mod msg;
pub mod read;

use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::recording::format::{Field, RecordingMeta, RecordingWriter, SensorMeta};
use msg::{decode_cloud, decode_tf, Layout, Transform};
use nalgebra::Isometry3;
use read::Bag;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// What to take from a bag.
#[derive(Debug, Clone, Default)]
pub struct BagJob {
    /// (sensor name, topic); empty: every PointCloud2 topic, each named
    /// after its topic.
    pub topics: Vec<(String, String)>,
    /// The reference sensor; None: the first by topic name.
    pub reference: Option<String>,
    /// The frame the extrinsics are expressed in.
    pub base_frame: String,
}

/// What the import wrote and dropped, per sensor.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SensorReport {
    pub name: String,
    pub topic: String,
    /// The cloud's frame and its extrinsic in the base frame.
    pub frame_id: String,
    pub nominal: PoseDeg,
    /// The per-point time field used, if any.
    pub time_field: Option<String>,
    pub scans: usize,
    pub points: u64,
    /// Points with a NaN or infinite coordinate.
    pub dropped_points: u64,
    /// Clouds stamped at or before the sensor's previous cloud.
    pub dropped_out_of_order: usize,
    /// Clouds with no finite point.
    pub dropped_empty: usize,
    /// Clouds that did not decode (the first reason in `warnings`).
    pub dropped_malformed: usize,
}

/// The import's outcome.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BagReport {
    pub sensors: Vec<SensorReport>,
    /// What the user should know: missing time fields, clouds that did not decode.
    pub warnings: Vec<String>,
}

/// Message types read, ROS 2 and ROS 1 spellings.
const CLOUD_TYPES: [&str; 2] = ["sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2"];
const TF_TYPES: [&str; 2] = ["tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage"];
const TF_STATIC: &str = "/tf_static";

/// Imports `src` (see `read::Bag::open`) into a new recording at `out`,
/// telling `progress(clouds done, clouds)` as it goes.
pub fn import_bag(job: &BagJob, src: &Path, out: &Path, progress: &dyn Fn(u64, u64)) -> Result<BagReport> {
    let bag = Bag::open(src)?;
    let survey = survey(&bag)?;
    let mut report = BagReport::default();
    let mut sensors = choose_sensors(job, &survey, &mut report)?;
    let reference = match &job.reference {
        Some(r) if sensors.iter().any(|s| &s.name == r) => r.clone(),
        Some(r) => {
            let names: Vec<&str> = sensors.iter().map(|s| s.name.as_str()).collect();
            return Err(Error::Input(format!("--reference {r}: the sensors are {}", names.join(", "))));
        }
        None => sensors[0].name.clone(),
    };
    let meta = RecordingMeta {
        format: 1,
        reference,
        sensors: sensors.iter().map(|s| s.meta()).collect(),
    };
    let mut w = RecordingWriter::create(out, meta)?;
    let total: u64 = sensors.iter().map(|s| survey.clouds[&s.report.topic].count).sum();
    let written = write_scans(&bag, &mut sensors, &mut w, total, progress, &mut report).and_then(|()| {
        if sensors.iter().all(|s| s.report.scans == 0) {
            return Err(Error::Input(format!(
                "{}: no cloud decoded: {}",
                src.display(),
                report.warnings.join("; ")
            )));
        }
        Ok(())
    });
    // A bag that breaks half-way leaves no half recording behind.
    if let Err(e) = written {
        let _ = crate::recording::format::remove_recording(out);
        return Err(e);
    }
    report.sensors = sensors.into_iter().map(|s| s.report).collect();
    Ok(report)
}

/// A PointCloud2 topic as the survey found it.
struct CloudTopic {
    count: u64,
    frame_id: String,
    layout: Layout,
}

/// The bag's cloud topics and its static transforms (child → transform).
struct Survey {
    clouds: BTreeMap<String, CloudTopic>,
    tf: HashMap<String, Transform>,
    saw_tf_static: bool,
}

fn survey(bag: &Bag) -> Result<Survey> {
    let mut s = Survey {
        clouds: BTreeMap::new(),
        tf: HashMap::new(),
        saw_tf_static: false,
    };
    let wanted = |topic: &str, ty: &str| CLOUD_TYPES.contains(&ty) || (topic == TF_STATIC && TF_TYPES.contains(&ty));
    bag.for_each(&wanted, &mut |m| {
        if m.topic == TF_STATIC {
            s.saw_tf_static = true;
            for t in decode_tf(m.data, m.wire).map_err(|e| Error::Input(format!("{TF_STATIC}: {e}")))? {
                s.tf.insert(t.child.trim_start_matches('/').to_string(), t);
            }
            return Ok(());
        }
        match s.clouds.get_mut(m.topic) {
            Some(c) => c.count += 1,
            // The first cloud that decodes gives the topic's frame and layout.
            None => {
                if let Ok(cloud) = decode_cloud(m.data, m.wire) {
                    if let Ok(layout) = Layout::of(&cloud) {
                        s.clouds.insert(
                            m.topic.to_string(),
                            CloudTopic {
                                count: 1,
                                frame_id: cloud.frame_id.clone(),
                                layout,
                            },
                        );
                    }
                }
            }
        }
        Ok(())
    })?;
    Ok(s)
}

/// A sensor of the recording being written.
struct Sensor {
    name: String,
    layout: Layout,
    report: SensorReport,
}

impl Sensor {
    fn meta(&self) -> SensorMeta {
        let mut fields = vec![Field::X, Field::Y, Field::Z];
        if self.layout.has_intensity() {
            fields.push(Field::Intensity);
        }
        if self.layout.has_ring() {
            fields.push(Field::Ring);
        }
        if self.layout.time_field().is_some() {
            fields.push(Field::T);
        }
        SensorMeta {
            name: self.name.clone(),
            fields,
            nominal: self.report.nominal,
        }
    }
}

/// A sensor's name from its topic: the path without a generic last part
/// (`/lidar/front/points` → `lidar_front`).
pub fn name_of_topic(topic: &str) -> String {
    const GENERIC: [&str; 7] = [
        "points",
        "points_raw",
        "pointcloud",
        "point_cloud",
        "cloud",
        "velodyne_points",
        "points2",
    ];
    let mut parts: Vec<&str> = topic.split('/').filter(|p| !p.is_empty()).collect();
    if parts.len() > 1 && parts.last().is_some_and(|l| GENERIC.contains(l)) {
        parts.pop();
    }
    let name: String = parts
        .join("_")
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() || name.starts_with('.') {
        "lidar".into()
    } else {
        name
    }
}

/// The cloud frame's pose in the base frame, chained through `/tf_static`.
fn chain(tf: &HashMap<String, Transform>, frame: &str, base: &str) -> Option<Isometry3<f64>> {
    let mut pose = Isometry3::identity();
    let mut at = frame.trim_start_matches('/');
    // A tree is at most as deep as it has frames; a loop is no tree.
    for _ in 0..=tf.len() {
        if at == base.trim_start_matches('/') {
            return Some(pose);
        }
        let t = tf.get(at)?;
        pose = t.pose * pose;
        at = t.parent.trim_start_matches('/');
    }
    None
}

fn choose_sensors(job: &BagJob, survey: &Survey, report: &mut BagReport) -> Result<Vec<Sensor>> {
    let found: Vec<&str> = survey.clouds.keys().map(String::as_str).collect();
    let picked: Vec<(String, String)> = if job.topics.is_empty() {
        let mut names: Vec<String> = Vec::new();
        found
            .iter()
            .map(|t| {
                let base = name_of_topic(t);
                let mut name = base.clone();
                let mut k = 2;
                while names.contains(&name) {
                    name = format!("{base}_{k}");
                    k += 1;
                }
                names.push(name.clone());
                (name, t.to_string())
            })
            .collect()
    } else {
        job.topics.clone()
    };
    if picked.is_empty() {
        return Err(Error::Input("the bag has no sensor_msgs/PointCloud2 topic".into()));
    }
    let tf = &survey.tf;
    let mut sensors = Vec::new();
    for (name, topic) in picked {
        let Some(c) = survey.clouds.get(&topic) else {
            return Err(Error::Input(format!(
                "topic {topic}: no PointCloud2 with x, y and z on it (the bag's cloud topics: {})",
                found.join(", ")
            )));
        };
        let Some(pose) = chain(tf, &c.frame_id, &job.base_frame) else {
            let why = if survey.saw_tf_static {
                let mut frames: Vec<&str> = tf.keys().map(String::as_str).collect();
                frames.sort_unstable();
                format!(
                    "{TF_STATIC} has no path from it to {:?} (its frames: {})",
                    job.base_frame,
                    frames.join(", ")
                )
            } else {
                format!("the bag has no {TF_STATIC}")
            };
            return Err(Error::Input(format!(
                "topic {topic}, frame {:?}: {why}; its deployed extrinsic is unknown",
                c.frame_id
            )));
        };
        if c.layout.time_field().is_none() {
            report.warnings.push(format!(
                "{topic}: no per-point time field ({}): its scans are not de-skewed",
                msg::TIME_FIELDS.join(", ")
            ));
        }
        sensors.push(Sensor {
            name: name.clone(),
            layout: c.layout.clone(),
            report: SensorReport {
                name,
                topic,
                frame_id: c.frame_id.clone(),
                nominal: PoseDeg::from_iso(&pose),
                time_field: c.layout.time_field().map(str::to_string),
                ..SensorReport::default()
            },
        });
    }
    Ok(sensors)
}

fn write_scans(
    bag: &Bag,
    sensors: &mut [Sensor],
    w: &mut RecordingWriter,
    total: u64,
    progress: &dyn Fn(u64, u64),
    report: &mut BagReport,
) -> Result<()> {
    // Owned keys: the reports the index points into are written below.
    let index: HashMap<String, usize> = sensors.iter().enumerate().map(|(i, s)| (s.report.topic.clone(), i)).collect();
    let mut last: Vec<Option<u64>> = vec![None; sensors.len()];
    let mut pts = Vec::new();
    let mut done = 0;
    let wanted = |topic: &str, ty: &str| CLOUD_TYPES.contains(&ty) && index.contains_key(topic);
    bag.for_each(&wanted, &mut |m| {
        let si = index[m.topic];
        let r = &mut sensors[si].report;
        progress(done, total);
        done += 1;
        let decoded = decode_cloud(m.data, m.wire).and_then(|c| {
            let layout = Layout::of(&c)?;
            let drops = msg::points(&c, &layout, &mut pts)?;
            Ok((c.stamp_ns, drops))
        });
        let (stamp, drops) = match decoded {
            Ok(d) => d,
            Err(e) => {
                if r.dropped_malformed == 0 {
                    report
                        .warnings
                        .push(format!("{}: a cloud at {} ns did not decode: {e}", m.topic, m.log_time_ns));
                }
                r.dropped_malformed += 1;
                return Ok(());
            }
        };
        // Sensor time; a driver that leaves the stamp empty gets the recorder's.
        let stamp = if stamp == 0 { m.log_time_ns } else { stamp };
        r.dropped_points += drops.non_finite;
        if last[si].is_some_and(|l| stamp <= l) {
            r.dropped_out_of_order += 1;
            return Ok(());
        }
        if pts.is_empty() {
            r.dropped_empty += 1;
            return Ok(());
        }
        w.write_scan(si, stamp, &pts)?;
        last[si] = Some(stamp);
        r.scans += 1;
        r.points += pts.len() as u64;
        Ok(())
    })
}
