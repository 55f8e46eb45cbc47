//! Vehicle identity (pure): the external vehicle tags of a train matched to the vehicles the DSP
//! found, giving each wheel record its `vehicle_id` and each wheel its [`WheelKey`] — the axle
//! and side in the vehicle's own frame, so that a vehicle is recognised in another position of
//! another train, or running reversed.
//!
//! # Rules
//! - The tags of a train are those read while it passed: from [`TAG_WINDOW_NS`] before its
//!   first axle to [`TAG_WINDOW_NS`] after its last axle at the site origin.
//! - Tag order (by time) is vehicle order in the direction of travel; the DSP's
//!   `vehicle_index` counts from the leading vehicle. Tag `k` names DSP vehicle `k`.
//! - When the counts differ, or the DSP could not group every axle into a vehicle, no id is set
//!   on any wheel of the train and every record gets a flag saying why: flatd never guesses.
//! - Axle in the vehicle = the record's axle index minus the vehicle's first axle index,
//!   counted from the vehicle's end 1 (reversed when the tag says the vehicle runs reversed).
//! - Side in the vehicle's frame: the left side looking towards end 1. It is the site rail's
//!   side for a forward vehicle travelling along site x, swapped when exactly one of
//!   "reversed" and "travelling against x" holds.
//! - "Travelling against x" is the direction the sensors measured (`WheelRecord::direction`).
//!   A tag's `direction` that disagrees with it is flagged on the record and not used (the
//!   order in which the axles cross the three sensors of a rail cannot be read backwards; a
//!   reader's direction is an installation setting). Only a record without a measured
//!   direction (one written before the field) takes the tag's, and along x without either.
//! - A tag's `wheel_loads_n` (a weigh-in-motion scale's or the consist's static loads, per
//!   axle from end 1 and side in the vehicle's frame) gives each wheel its
//!   `static_load_ext_n` by the same axle and side; a count other than the vehicle's axles
//!   sets none and flags the records (`external load: ...`).

use std::collections::BTreeMap;

use flatd_types::{FlagCode, Orientation, QualityFlag, Side, VehicleTag, WheelRecord};

use crate::WheelKey;

/// Margin around a train's axle passage times within which its vehicles' tags are taken, ns.
/// Two passages are at least the DSP's 4 s quiet window apart, so 2 s cannot reach a
/// neighbouring train's tags, and it covers a reader up to 2 s of travel from the origin.
pub const TAG_WINDOW_NS: i64 = 2_000_000_000;

/// Prefix of the detail of the flag set when tags and vehicles do not match.
pub const MISMATCH_DETAIL: &str = "vehicle identity";

/// What matching did for one train.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Identified {
    /// Every wheel has its vehicle id and key; `vehicles` tags were used.
    Matched {
        /// Vehicles identified.
        vehicles: usize,
    },
    /// No id was set; the reason (also on each record's flag).
    Mismatch(String),
}

/// The tags within the window of a train whose axles passed the origin at `first_ns..=last_ns`,
/// in time order.
pub fn tags_for_train(tags: &[VehicleTag], first_ns: i64, last_ns: i64) -> Vec<VehicleTag> {
    let lo = first_ns.saturating_sub(TAG_WINDOW_NS);
    let hi = last_ns.saturating_add(TAG_WINDOW_NS);
    let mut v: Vec<VehicleTag> = tags
        .iter()
        .filter(|t| (lo..=hi).contains(&t.time_ns))
        .cloned()
        .collect();
    v.sort_by_key(|t| t.time_ns);
    v
}

/// Matches `tags` (those of this train, see [`tags_for_train`]) to the records of ONE train
/// passage: sets `vehicle_id` on every record and returns each record's key (same order), or
/// flags every record and returns no keys.
pub fn identify(
    records: &mut [WheelRecord],
    tags: &[VehicleTag],
) -> (Identified, Vec<Option<WheelKey>>) {
    let mut keys = vec![None; records.len()];
    if records.is_empty() {
        return (Identified::Matched { vehicles: 0 }, keys);
    }
    // Per DSP vehicle: first axle index and number of axles.
    let mut vehicles: BTreeMap<u32, (u32, u32)> = BTreeMap::new();
    let mut ungrouped = 0usize;
    for r in records.iter() {
        match r.vehicle_index {
            Some(v) => {
                let e = vehicles.entry(v).or_insert((r.axle_index, r.axle_index));
                e.0 = e.0.min(r.axle_index);
                e.1 = e.1.max(r.axle_index);
            }
            None => ungrouped += 1,
        }
    }
    let n_vehicles = vehicles.len();
    let contiguous = vehicles.keys().copied().eq(0..n_vehicles as u32);
    let reason = if ungrouped > 0 {
        Some(format!(
            "{MISMATCH_DETAIL}: the DSP grouped {} of {} wheels into no vehicle; {} tags; no vehicle id set",
            ungrouped,
            records.len(),
            tags.len()
        ))
    } else if !contiguous {
        Some(format!(
            "{MISMATCH_DETAIL}: DSP vehicle indices {:?} are not 0..{n_vehicles}; no vehicle id set",
            vehicles.keys().collect::<Vec<_>>()
        ))
    } else if tags.len() != n_vehicles {
        Some(format!(
            "{MISMATCH_DETAIL}: {} tags read, the DSP found {n_vehicles} vehicles; no vehicle id set",
            tags.len()
        ))
    } else {
        None
    };
    if let Some(reason) = reason {
        for r in records.iter_mut() {
            r.vehicle_id = None;
            r.flags.push(QualityFlag {
                code: FlagCode::Other,
                channel: None,
                detail: reason.clone(),
            });
        }
        return (Identified::Mismatch(reason), keys);
    }
    for (r, key) in records.iter_mut().zip(keys.iter_mut()) {
        let Some(v) = r.vehicle_index else { continue };
        let (first, last) = vehicles[&v];
        *key = Some(identify_wheel(r, &tags[v as usize], first, last));
    }
    (
        Identified::Matched {
            vehicles: n_vehicles,
        },
        keys,
    )
}

/// Gives `r` the id of its vehicle's `tag` (and its external static load, when the tag
/// gives `wheel_loads_n` for as many axles as the vehicle has) and returns its key;
/// `first..=last` are the axle indices of the vehicle in the train. The rules of
/// [`identify`] for one wheel; a caller that matches a train vehicle by vehicle (bogie
/// release) uses it with the vehicle's tag.
pub fn identify_wheel(r: &mut WheelRecord, tag: &VehicleTag, first: u32, last: u32) -> WheelKey {
    let reversed = tag.orientation == Some(Orientation::Reversed);
    // The direction of travel: the sensors' (the record's), which the tag's must agree with.
    let against_x = match (r.direction, tag.direction) {
        (Some(measured), Some(said)) if measured != said => {
            r.flags.push(QualityFlag {
                code: FlagCode::Other,
                channel: None,
                detail: format!(
                    "{MISMATCH_DETAIL}: tag `{}` says direction {said}, the sensors measured \
                     {measured}: the vehicle's sides are taken from the sensors' direction",
                    tag.vehicle_id
                ),
            });
            measured == -1
        }
        (Some(measured), _) => measured == -1,
        (None, said) => said == Some(-1),
    };
    let axle = if reversed {
        last.saturating_sub(r.axle_index)
    } else {
        r.axle_index.saturating_sub(first)
    };
    let side = if reversed != against_x {
        match r.side {
            Side::Left => Side::Right,
            Side::Right => Side::Left,
        }
    } else {
        r.side
    };
    r.vehicle_id = Some(tag.vehicle_id.clone());
    // The external static load, when the tag gives one per wheel of the vehicle the DSP
    // found; another count is a mismatch, said on the record and never guessed.
    match tag.wheel_load(axle, side, last.saturating_sub(first) + 1) {
        Ok(load) => r.static_load_ext_n = load,
        Err(why) => {
            r.static_load_ext_n = None;
            r.flags.push(QualityFlag {
                code: FlagCode::Other,
                channel: None,
                detail: why,
            });
        }
    }
    WheelKey {
        vehicle_id: tag.vehicle_id.clone(),
        axle_index: axle,
        side,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A train of `cars` 4-axle vehicles, both wheels per axle, as the DSP gives it.
    fn train(cars: u32) -> Vec<WheelRecord> {
        let mut v = Vec::new();
        for a in 0..4 * cars {
            for side in [Side::Left, Side::Right] {
                v.push(WheelRecord {
                    train_index: 0,
                    axle_index: a,
                    side,
                    bogie_index: Some(a / 2),
                    vehicle_index: Some(a / 4),
                    vehicle_id: None,
                    speed_mps: 20.0,
                    passage_time_ns: 1_000_000_000 + a as i64 * 100_000_000,
                    direction: None,
                    impact_detected: false,
                    impact_time_ns: None,
                    impact_position_m: None,
                    features: None,
                    sensor_features: Vec::new(),
                    corrected_features: None,
                    severity: None,
                    static_load_est_n: None,
                    static_load_ext_n: None,
                    strike_force_n: None,
                    strike_unloading_n: None,
                    estimate: None,
                    flags: vec![],
                });
            }
        }
        v
    }

    fn tag(t_ns: i64, id: &str, o: Option<Orientation>, d: Option<i8>) -> VehicleTag {
        VehicleTag {
            time_ns: t_ns,
            vehicle_id: id.into(),
            orientation: o,
            direction: d,
            wheel_loads_n: None,
        }
    }

    #[test]
    fn forward_vehicles_get_ids_and_axles_within_the_vehicle() {
        let mut recs = train(3);
        let tags = [
            tag(1, "A", None, None),
            tag(2, "B", Some(Orientation::Forward), Some(1)),
            tag(3, "C", None, None),
        ];
        let (out, keys) = identify(&mut recs, &tags);
        assert_eq!(out, Identified::Matched { vehicles: 3 });
        for (r, k) in recs.iter().zip(&keys) {
            let k = k.as_ref().unwrap();
            let want = ["A", "B", "C"][(r.axle_index / 4) as usize];
            assert_eq!(r.vehicle_id.as_deref(), Some(want));
            assert_eq!(k.vehicle_id, want);
            assert_eq!(k.axle_index, r.axle_index % 4);
            assert_eq!(k.side, r.side);
        }
    }

    #[test]
    fn the_same_vehicle_in_another_position_reversed_or_against_x_has_the_same_keys() {
        // Vehicle "V" leads train 1 forward along x; in train 2 it is the second car, reversed,
        // travelling against x. Its wheel (axle 1 from end 1, left side) is then axle 2 from
        // the vehicle's leading end, and reversed + against x cancel: same rail side.
        let mut t1 = train(2);
        let (_, k1) = identify(
            &mut t1,
            &[tag(0, "V", None, Some(1)), tag(1, "W", None, Some(1))],
        );
        let i1 = t1
            .iter()
            .position(|r| r.axle_index == 1 && r.side == Side::Left)
            .unwrap();
        let mut t2 = train(2);
        let (_, k2) = identify(
            &mut t2,
            &[
                tag(0, "W", None, Some(-1)),
                tag(1, "V", Some(Orientation::Reversed), Some(-1)),
            ],
        );
        // Vehicle V is DSP vehicle 1: axles 4..=7; axle 1 from end 1 reversed = 4 + (3 - 1) = 6.
        let i2 = t2
            .iter()
            .position(|r| r.axle_index == 6 && r.side == Side::Left)
            .unwrap();
        assert_eq!(k1[i1], k2[i2]);
        assert_eq!(
            k1[i1],
            Some(WheelKey {
                vehicle_id: "V".into(),
                axle_index: 1,
                side: Side::Left
            })
        );
        // Reversed alone (travelling along x) swaps the side.
        let mut t3 = train(1);
        let (_, k3) = identify(
            &mut t3,
            &[tag(0, "V", Some(Orientation::Reversed), Some(1))],
        );
        let i3 = t3
            .iter()
            .position(|r| r.axle_index == 2 && r.side == Side::Right)
            .unwrap();
        assert_eq!(k3[i3], k1[i1]);
        // Every key of a vehicle is distinct (a bijection onto its 8 wheels).
        let set: std::collections::BTreeSet<_> = k2.iter().flatten().collect();
        assert_eq!(set.len(), 16);
    }

    /// The sensors' direction sets the sides: a train measured against x whose tags give no
    /// direction keys its wheels as the same train with tags that say -1, and differently
    /// from one measured along x; a tag that contradicts the sensors is flagged and not used.
    #[test]
    fn the_measured_direction_sets_the_sides_and_a_contradicting_tag_is_flagged() {
        let keys = |measured: Option<i8>, said: Option<i8>| {
            let mut t = train(1);
            for r in &mut t {
                r.direction = measured;
            }
            let (out, k) = identify(&mut t, &[tag(0, "V", None, said)]);
            assert_eq!(out, Identified::Matched { vehicles: 1 });
            (t, k)
        };
        let (_, by_tag) = keys(None, Some(-1));
        let (t, by_sensors) = keys(Some(-1), None);
        assert_eq!(by_sensors, by_tag, "measured -1 as the tag's -1");
        assert!(t.iter().all(|r| r.flags.is_empty()), "{:?}", t[0].flags);
        let (_, along) = keys(Some(1), None);
        // Against x the left rail is the vehicle's right: every key differs from along x.
        for (a, b) in along.iter().zip(&by_sensors) {
            let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
            assert_eq!(a.axle_index, b.axle_index);
            assert_ne!(a.side, b.side);
        }
        // A tag saying -1 for a train the sensors measured along x: the sensors' sides, flagged.
        let (t, contradicted) = keys(Some(1), Some(-1));
        assert_eq!(contradicted, along);
        for r in &t {
            assert_eq!(r.vehicle_id.as_deref(), Some("V"));
            assert!(
                r.flags.iter().any(|f| f.detail.starts_with(MISMATCH_DETAIL)
                    && f.detail
                        .contains("says direction -1, the sensors measured 1")),
                "{:?}",
                r.flags
            );
        }
        // Agreeing, no flag.
        let (t, agreed) = keys(Some(-1), Some(-1));
        assert_eq!(agreed, by_tag);
        assert!(t.iter().all(|r| r.flags.is_empty()));
    }

    #[test]
    fn count_mismatch_or_ungrouped_axles_set_no_id_and_flag_every_wheel() {
        let mut recs = train(3);
        let (out, keys) = identify(
            &mut recs,
            &[tag(0, "A", None, None), tag(1, "B", None, None)],
        );
        assert!(
            matches!(&out, Identified::Mismatch(m) if m.contains("2 tags read, the DSP found 3 vehicles"))
        );
        assert!(keys.iter().all(Option::is_none));
        assert!(recs.iter().all(|r| r.vehicle_id.is_none()
            && r.flags
                .iter()
                .any(|f| f.code == FlagCode::Other && f.detail.starts_with(MISMATCH_DETAIL))));

        let mut recs = train(1);
        recs[3].vehicle_index = None;
        let (out, _) = identify(&mut recs, &[tag(0, "A", None, None)]);
        assert!(matches!(out, Identified::Mismatch(_)));
        assert!(recs.iter().all(|r| r.vehicle_id.is_none()));

        let mut recs = train(1);
        let (out, _) = identify(&mut recs, &[]);
        assert!(matches!(&out, Identified::Mismatch(m) if m.contains("0 tags")));
    }

    #[test]
    fn window_selects_only_this_trains_tags_in_time_order() {
        let tags = [
            tag(5_000_000_000, "late", None, None),
            tag(1_500_000_000, "b", None, None),
            tag(1_000_000_000, "a", None, None),
            tag(-2_000_000_000, "early", None, None),
        ];
        let got: Vec<String> = tags_for_train(&tags, 1_000_000_000, 2_000_000_000)
            .into_iter()
            .map(|t| t.vehicle_id)
            .collect();
        assert_eq!(got, ["a", "b"]);
    }
}
