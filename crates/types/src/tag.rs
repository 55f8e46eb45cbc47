//! External vehicle identity: one tag per vehicle as a wayside RFID/AEI tag reader reports it,
//! the input that lets flatd recognise a wheel on its next passage.

use serde::{Deserialize, Serialize};

/// Which way a vehicle runs relative to its own numbering.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// The vehicle's end 1 (its axle 1) leads in the direction of travel.
    #[default]
    Forward,
    /// The vehicle's end 2 leads: its axles pass in reverse order and its sides are swapped.
    Reversed,
}

/// One vehicle tag read at the site (MCAP topic `/flatd/vehicle_tags`, one JSON message per
/// tagged vehicle; `docs/recording-format.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleTag {
    /// Time the tag was read (the vehicle's centre at the reader), ns, on the samples' clock.
    pub time_ns: i64,
    /// The vehicle's identity as the tag gives it (e.g. a UIC/EVN number).
    pub vehicle_id: String,
    /// Orientation, when the reader reports it (absent: forward).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orientation: Option<Orientation>,
    /// Direction of travel in site coordinates (+1 along x, -1 against), when the reader
    /// reports it (absent: +1). Needed to name a wheel's side in the vehicle's own frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction: Option<i8>,
    /// Static wheel loads of the vehicle from outside the accelerometers, N (a weigh-in-motion
    /// scale beside the site, or the consist's loading records), when the source gives them:
    /// one `[left, right]` pair per axle, counted from the vehicle's end 1, the sides in the
    /// vehicle's frame (left looking towards end 1), as the per-wheel history key counts them
    /// (`docs/recording-format.md`). Used only when the count equals the vehicle's axles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_loads_n: Option<Vec<[f64; 2]>>,
}

impl VehicleTag {
    /// What makes a parsed tag unusable, if anything: an empty id, a direction other than
    /// +-1, or wheel loads that are empty or not finite and positive (named by axle and side).
    pub fn check(&self) -> Result<(), String> {
        if self.vehicle_id.trim().is_empty() {
            return Err("empty vehicle_id".into());
        }
        if let Some(d) = self.direction {
            if d != 1 && d != -1 {
                return Err(format!("direction {d}, expected 1 or -1"));
            }
        }
        if let Some(loads) = &self.wheel_loads_n {
            if loads.is_empty() {
                return Err("wheel_loads_n is empty (leave it out when no load is known)".into());
            }
            for (a, pair) in loads.iter().enumerate() {
                for (side, v) in ["left", "right"].iter().zip(pair) {
                    if !(v.is_finite() && *v > 0.0) {
                        return Err(format!(
                            "wheel_loads_n axle {a} {side}: {v} N is not a finite positive load"
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The external static load of one wheel, N: the tag's `wheel_loads_n` at `axle` (from
    /// end 1) and `side` (in the vehicle's frame), when the tag gives loads for exactly
    /// `n_axles` axles. `Err` says why not when it gives loads for another count.
    pub fn wheel_load(
        &self,
        axle: u32,
        side: crate::Side,
        n_axles: u32,
    ) -> Result<Option<f64>, String> {
        let Some(loads) = &self.wheel_loads_n else {
            return Ok(None);
        };
        if loads.len() != n_axles as usize {
            return Err(format!(
                "external load: the tag of {} gives wheel loads for {} axles, the DSP found {n_axles} in the vehicle; not used",
                self.vehicle_id,
                loads.len()
            ));
        }
        let pair = loads[axle as usize];
        Ok(Some(match side {
            crate::Side::Left => pair[0],
            crate::Side::Right => pair[1],
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Side;

    fn tag(loads: Option<Vec<[f64; 2]>>) -> VehicleTag {
        VehicleTag {
            time_ns: 5,
            vehicle_id: "V-1".into(),
            orientation: None,
            direction: None,
            wheel_loads_n: loads,
        }
    }

    /// A tag's wheel loads: one per axle and side in the vehicle's frame, used only for a
    /// vehicle of as many axles; empty or non-positive loads make the tag unusable, named.
    #[test]
    fn wheel_loads_are_checked_and_read_by_axle_and_side() {
        let t = tag(Some(vec![[61e3, 62e3], [63e3, 64e3]]));
        assert_eq!(t.check(), Ok(()));
        assert_eq!(t.wheel_load(0, Side::Left, 2), Ok(Some(61e3)));
        assert_eq!(t.wheel_load(1, Side::Right, 2), Ok(Some(64e3)));
        let e = t.wheel_load(1, Side::Right, 4).unwrap_err();
        assert!(
            e.contains("V-1") && e.contains("2 axles") && e.contains("found 4"),
            "{e}"
        );
        assert_eq!(tag(None).wheel_load(3, Side::Left, 4), Ok(None));
        assert_eq!(tag(None).check(), Ok(()));
        assert!(tag(Some(vec![])).check().unwrap_err().contains("empty"));
        let e = tag(Some(vec![[61e3, 62e3], [63e3, -1.0]]))
            .check()
            .unwrap_err();
        assert!(e.contains("axle 1 right") && e.contains("-1"), "{e}");
        let e = tag(Some(vec![[f64::NAN, 62e3]])).check().unwrap_err();
        assert!(e.contains("axle 0 left"), "{e}");
        let mut t = tag(None);
        t.direction = Some(2);
        assert!(t.check().unwrap_err().contains("direction 2"));
        t.direction = None;
        t.vehicle_id = " ".into();
        assert!(t.check().unwrap_err().contains("empty vehicle_id"));
        // The JSON form, as a reader or scale sends it.
        let j: VehicleTag = serde_json::from_str(
            r#"{"time_ns": 9, "vehicle_id": "V-2", "wheel_loads_n": [[60000.0, 60500.0]]}"#,
        )
        .unwrap();
        assert_eq!(j.wheel_loads_n, Some(vec![[60000.0, 60500.0]]));
    }
}
