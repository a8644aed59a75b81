//! How to feed and read models that do not follow anyd's own convention: the `[interface]` table
//! of `ensemble.toml`.
//!
//! anyd's models take `image` (CHW RGB in [0, 1], normalised inside the graph), `command`
//! (one-hot left, forward, right), `speed` (m/s) and `region` (an index into the region map's
//! vocabulary), and output `waypoints` in metres, x right and y forward. Models trained by other
//! codebases differ in names, channel order, input size, pixel scale, how the region is encoded
//! and how the output is laid out and normalised. The table maps such an interface onto anyd's
//! without touching the model file; every field defaults to anyd's convention.
//!
//! ```
//! use anyd_pseudolabel::{Axis, ChannelOrder, Interface};
//! // The authors' public AnyD code (h2xlab/anyd): BGR 225×400 in [0, 1], a city index, one
//! // branch for the commanded manoeuvre, normalised as (x/25, (y-25)/25).
//! let iface: Interface = toml::from_str(r#"
//!     channel_order = "BGR"
//!     input_size = [225, 400]
//!     region = "city"
//!     city_index = { PIT = 0, WDC = 1, MIA = 2, ATX = 3, PAO = 4, DTW = 5, BOS = 6, SGP = 7, PHX = 8, SFO = 9 }
//!     other_city = 10
//!     output = "pred"
//!     output_layout = "commanded"
//!     output_scale = [25.0, 25.0]
//!     output_offset = [0.0, 25.0]
//! "#).unwrap();
//! iface.validate().unwrap();
//! assert_eq!(iface.channel_order, ChannelOrder::Bgr);
//! assert_eq!(iface.output_axes, [Axis::Right, Axis::Forward]);
//! // A normalised (0.1, 0.2) is 2.5 m to the right and 30 m ahead.
//! assert_eq!(iface.to_metres([0.1, 0.2]), [2.5, 30.0]);
//! assert!(Interface::default().is_anyd_pixels());
//! ```

use std::borrow::Cow;
use std::collections::BTreeMap;

use anyd_regions::RegionMap;
use serde::{Deserialize, Serialize};

use crate::convention::COMMANDS;

/// Channel order of the image input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ChannelOrder {
    #[serde(rename = "RGB")]
    Rgb,
    #[serde(rename = "BGR")]
    Bgr,
}

/// What one output channel of a waypoint measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    Right,
    Left,
    Forward,
    Backward,
}

/// How the waypoint output is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputLayout {
    /// From the output's shape: `[N,3,K,2]` is every command, `[N,K,2]` the commanded one.
    Auto,
    /// `[N,K,2]`: the branch of the command fed (the model is run once per command).
    Commanded,
    /// `[N,3,K,2]`: all three branches, in `command_order`.
    All,
}

/// A model's interface, mapped onto anyd's convention. See the [module docs](self).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Interface {
    /// Name of the image input, `[N,3,H,W]` float.
    pub image: String,
    pub channel_order: ChannelOrder,
    /// `[H, W]` the frames are resized to (the full frame, no crop). Without it: the model's
    /// `anyd.input_size` metadata, else the image input's static shape.
    pub input_size: Option<[usize; 2]>,
    /// The value fed for a full-intensity channel: 1 (values in [0, 1]) or 255.
    pub pixel_max: f32,
    /// Per-channel mean and standard deviation that anyd subtracts and divides by, after the
    /// scaling to `pixel_max`, in the model's channel order; absent when the model normalises.
    pub mean: Option<[f32; 3]>,
    pub std: Option<[f32; 3]>,
    /// Name of the one-hot command input `[N,3]`, if the model has one.
    pub command: String,
    /// The commands in the order of the one-hot vector and of the output's branches.
    pub command_order: [String; 3],
    /// Name of the speed input `[N]` float, m/s.
    pub speed: String,
    /// Name of the region input `[N]` int64.
    pub region: String,
    /// The region input as a city index (`{ PIT = 0, … }`), for models conditioned on cities;
    /// absent: the index of the region id in the map's vocabulary (anyd's).
    pub city_index: Option<BTreeMap<String, i64>>,
    /// The index fed for cities not in `city_index`; absent: such frames are refused at load time.
    pub other_city: Option<i64>,
    /// Name of the waypoint output.
    pub output: String,
    pub output_layout: OutputLayout,
    /// What the output's two channels measure.
    pub output_axes: [Axis; 2],
    /// De-normalisation to metres per output channel: `value · scale + offset`, then the axis sign.
    pub output_scale: [f32; 2],
    pub output_offset: [f32; 2],
}

impl Default for Interface {
    fn default() -> Self {
        Interface {
            image: "image".into(),
            channel_order: ChannelOrder::Rgb,
            input_size: None,
            pixel_max: 1.0,
            mean: None,
            std: None,
            command: "command".into(),
            command_order: COMMANDS.map(String::from),
            speed: "speed".into(),
            region: "region".into(),
            city_index: None,
            other_city: None,
            output: "waypoints".into(),
            output_layout: OutputLayout::Auto,
            output_axes: [Axis::Right, Axis::Forward],
            output_scale: [1.0, 1.0],
            output_offset: [0.0, 0.0],
        }
    }
}

impl Interface {
    /// Checks every field's range and how the fields fit together; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        for (field, name) in [
            ("image", &self.image),
            ("command", &self.command),
            ("speed", &self.speed),
            ("region", &self.region),
            ("output", &self.output),
        ] {
            if name.trim().is_empty() {
                return Err(format!("{field}: the input or output name is empty"));
            }
        }
        let inputs = [&self.image, &self.command, &self.speed, &self.region];
        if let Some(i) = (1..inputs.len()).find(|&i| inputs[..i].contains(&inputs[i])) {
            return Err(format!("two inputs are both named {:?}", inputs[i]));
        }
        if let Some([h, w]) = self.input_size {
            if h == 0 || w == 0 || h > 8192 || w > 8192 {
                return Err(format!(
                    "input_size [{h}, {w}]: each side must be 1 to 8192"
                ));
            }
        }
        if !(self.pixel_max == 1.0 || self.pixel_max == 255.0) {
            return Err(format!("pixel_max {}: must be 1 or 255", self.pixel_max));
        }
        match (&self.mean, &self.std) {
            (Some(m), Some(s)) => {
                if m.iter().any(|v| !v.is_finite()) || s.iter().any(|v| !v.is_finite() || *v <= 0.0)
                {
                    return Err(format!(
                        "mean {m:?} / std {s:?}: must be finite, std above 0"
                    ));
                }
            }
            (None, None) => {}
            _ => return Err("mean and std: give both or neither".into()),
        }
        let mut order: Vec<&str> = self.command_order.iter().map(String::as_str).collect();
        order.sort_unstable();
        let mut want = COMMANDS.to_vec();
        want.sort_unstable();
        if order != want {
            return Err(format!(
                "command_order {:?}: must name left, forward and right once each",
                self.command_order
            ));
        }
        if let Some(table) = &self.city_index {
            if table.is_empty() {
                return Err("city_index is empty".into());
            }
            if let Some((city, i)) = table.iter().find(|(_, i)| **i < 0) {
                return Err(format!("city_index: {city} = {i} is negative"));
            }
        } else if self.other_city.is_some() {
            return Err("other_city needs a city_index".into());
        }
        if self.other_city.is_some_and(|i| i < 0) {
            return Err(format!(
                "other_city {}: is negative",
                self.other_city.unwrap()
            ));
        }
        let lateral = |a: Axis| matches!(a, Axis::Right | Axis::Left);
        if lateral(self.output_axes[0]) == lateral(self.output_axes[1]) {
            return Err(format!(
                "output_axes {:?}: one must be right or left, the other forward or backward",
                self.output_axes
            ));
        }
        if self
            .output_scale
            .iter()
            .any(|v| !v.is_finite() || *v == 0.0)
            || self.output_offset.iter().any(|v| !v.is_finite())
        {
            return Err(format!(
                "output_scale {:?} / output_offset {:?}: must be finite, scale not 0",
                self.output_scale, self.output_offset
            ));
        }
        Ok(())
    }

    /// Whether anyd's canonical pixels (CHW RGB in [0, 1]) are fed as they are.
    pub fn is_anyd_pixels(&self) -> bool {
        self.channel_order == ChannelOrder::Rgb && self.pixel_max == 1.0 && self.mean.is_none()
    }

    /// anyd's canonical pixels of `n` frames (CHW RGB in [0, 1]) as this model takes them.
    pub fn feed_pixels<'a>(&self, pixels: &'a [f32], plane: usize) -> Cow<'a, [f32]> {
        if self.is_anyd_pixels() {
            return Cow::Borrowed(pixels);
        }
        let mut out = vec![0f32; pixels.len()];
        for (src, dst) in pixels
            .chunks_exact(3 * plane)
            .zip(out.chunks_exact_mut(3 * plane))
        {
            for c in 0..3 {
                let from = match self.channel_order {
                    ChannelOrder::Rgb => c,
                    ChannelOrder::Bgr => 2 - c,
                };
                let (shift, div) = match (&self.mean, &self.std) {
                    (Some(m), Some(s)) => (m[c], s[c]),
                    _ => (0.0, 1.0),
                };
                let src = &src[from * plane..(from + 1) * plane];
                for (d, s) in dst[c * plane..(c + 1) * plane].iter_mut().zip(src) {
                    *d = (s * self.pixel_max - shift) / div;
                }
            }
        }
        Cow::Owned(out)
    }

    /// The one-hot position of anyd's command `c` (0 left, 1 forward, 2 right) in this model.
    pub fn command_position(&self, c: usize) -> usize {
        self.command_order
            .iter()
            .position(|name| name == COMMANDS[c])
            .expect("validated: a permutation")
    }

    /// One output waypoint in metres, `[x right, y forward]`.
    pub fn to_metres(&self, v: [f32; 2]) -> [f32; 2] {
        let mut out = [0f32; 2];
        for (i, value) in v.into_iter().enumerate() {
            let m = value * self.output_scale[i] + self.output_offset[i];
            match self.output_axes[i] {
                Axis::Right => out[0] = m,
                Axis::Left => out[0] = -m,
                Axis::Forward => out[1] = m,
                Axis::Backward => out[1] = -m,
            }
        }
        out
    }

    /// Whether outputs are anyd's metres as they are.
    pub fn is_anyd_output(&self) -> bool {
        self.output_axes == [Axis::Right, Axis::Forward]
            && self.output_scale == [1.0, 1.0]
            && self.output_offset == [0.0, 0.0]
    }

    /// The largest region value plus one: what the region input accepts.
    pub(crate) fn city_index_bound(&self) -> Option<i64> {
        let table = self.city_index.as_ref()?;
        let max = table.values().copied().chain(self.other_city).max()?;
        Some(max + 1)
    }

    /// The city-index value fed for each region of `map`'s vocabulary (the region's city, else
    /// `other_city`); an error names the map's cities the table lacks.
    pub(crate) fn city_inputs(&self, map: &RegionMap) -> Option<Result<Vec<i64>, String>> {
        let table = self.city_index.as_ref()?;
        let city_of = |id: &str| {
            map.cities
                .iter()
                .find(|c| c.code == id || c.regions.iter().any(|r| r.id == id))
                .map(|c| c.code.as_str())
        };
        let mut missing: Vec<&str> = Vec::new();
        let values: Vec<i64> = map
            .vocabulary
            .iter()
            .map(|id| {
                let city = city_of(id).unwrap_or(id);
                match table.get(city).copied().or(self.other_city) {
                    Some(v) => v,
                    None => {
                        if !missing.contains(&city) {
                            missing.push(city);
                        }
                        -1
                    }
                }
            })
            .collect();
        Some(if missing.is_empty() {
            Ok(values)
        } else {
            Err(format!(
                "the region map's cities {} are not in [interface] city_index ({}) and there is no other_city",
                missing.join(", "),
                table.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_bad_field_is_named() {
        let bad = |toml_text: &str, needle: &str| {
            let i: Interface = toml::from_str(toml_text).unwrap();
            let err = i.validate().unwrap_err();
            assert!(err.contains(needle), "{toml_text}: {err}");
        };
        bad("pixel_max = 2.0", "pixel_max 2");
        bad("mean = [0.5, 0.5, 0.5]", "give both or neither");
        bad(
            "mean = [0.5, 0.5, 0.5]\nstd = [0.2, 0.0, 0.2]",
            "std above 0",
        );
        bad(
            "command_order = [\"left\", \"left\", \"right\"]",
            "command_order",
        );
        bad("output_axes = [\"right\", \"left\"]", "output_axes");
        bad("output_scale = [0.0, 1.0]", "output_scale");
        bad("other_city = 3", "other_city needs a city_index");
        bad("input_size = [0, 10]", "input_size [0, 10]");
        bad("speed = \"image\"", "both named \"image\"");
        assert!(toml::from_str::<Interface>("colour = \"BGR\"").is_err());
        Interface::default().validate().unwrap();
    }

    #[test]
    fn pixels_are_reordered_scaled_and_normalised() {
        // One 1×2 frame: R = [0, 1], G = [0.5, 0.5], B = [1, 0].
        let px = [0.0, 1.0, 0.5, 0.5, 1.0, 0.0];
        let i = Interface {
            channel_order: ChannelOrder::Bgr,
            pixel_max: 255.0,
            ..Interface::default()
        };
        assert_eq!(
            &*i.feed_pixels(&px, 2),
            &[255.0, 0.0, 127.5, 127.5, 0.0, 255.0]
        );
        let i = Interface {
            mean: Some([0.5, 0.5, 0.5]),
            std: Some([0.5, 0.25, 0.5]),
            ..Interface::default()
        };
        assert_eq!(&*i.feed_pixels(&px, 2), &[-1.0, 1.0, 0.0, 0.0, 1.0, -1.0]);
        assert!(matches!(
            Interface::default().feed_pixels(&px, 2),
            Cow::Borrowed(_)
        ));
    }

    #[test]
    fn outputs_are_de_normalised_onto_anyds_axes() {
        let i = Interface {
            output_axes: [Axis::Forward, Axis::Left],
            output_scale: [10.0, 2.0],
            output_offset: [1.0, 0.0],
            ..Interface::default()
        };
        assert_eq!(i.to_metres([0.5, 1.5]), [-3.0, 6.0]);
        let order = Interface {
            command_order: ["right".into(), "left".into(), "forward".into()],
            ..Interface::default()
        };
        assert_eq!(
            (0..3)
                .map(|c| order.command_position(c))
                .collect::<Vec<_>>(),
            [1, 2, 0]
        );
    }
}
