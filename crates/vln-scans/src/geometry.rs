//! The 36 discretised views of a panorama and the directions between viewpoints.
//!
//! Matterport convention: heading is measured clockwise from +y (so `atan2(dx, dy)`),
//! elevation up from the horizon. View `ix` looks at heading `(ix % 12)·30°` and elevation
//! `(ix / 12 − 1)·30°`, i.e. rows 0, 1, 2 look down, level and up.

use crate::Scan;
use std::f64::consts::PI;

/// Views per panorama: 12 headings × 3 elevations.
pub const NUM_VIEWS: usize = 36;
/// Angular step between neighbouring views.
pub const VIEW_STEP: f64 = PI / 6.0;

/// Absolute heading of view `ix`, radians in [0, 2π).
pub fn view_heading(ix: usize) -> f64 {
    (ix % 12) as f64 * VIEW_STEP
}

/// Elevation of view `ix`, radians (−30°, 0°, +30°).
pub fn view_elevation(ix: usize) -> f64 {
    ((ix / 12) as f64 - 1.0) * VIEW_STEP
}

/// Wraps an angle into (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let mut x = a.rem_euclid(2.0 * PI);
    if x > PI {
        x -= 2.0 * PI;
    }
    x
}

/// Heading (clockwise from +y, in [0, 2π)) and elevation of the direction `from → to`.
pub fn heading_elevation(from: &nalgebra::Point3<f64>, to: &nalgebra::Point3<f64>) -> (f64, f64) {
    let d = to - from;
    let heading = d.x.atan2(d.y).rem_euclid(2.0 * PI);
    let elevation = d.z.atan2(d.x.hypot(d.y));
    (heading, elevation)
}

/// The view whose centre is closest to a direction: the smallest
/// `sqrt(Δheading² + Δelevation²)` over the 36 views, first index on ties (the DUET rule).
pub fn closest_view(heading: f64, elevation: f64) -> usize {
    let mut best = (f64::INFINITY, 0);
    for ix in 0..NUM_VIEWS {
        let dh = wrap_pi(heading - view_heading(ix));
        let de = elevation - view_elevation(ix);
        let d = (dh * dh + de * de).sqrt();
        if d < best.0 {
            best = (d, ix);
        }
    }
    best.1
}

/// Half the horizontal field of view the simulator uses to decide which neighbours a view
/// shows: `vfov · width / height / 2` for its 640×480 camera with a 60° VFOV, i.e. 40° (the
/// simulator's linear estimate; the true half-HFOV is 37.6°). Only the heading is checked.
pub const SIM_HALF_HFOV: f64 = (PI / 3.0) * (640.0 / 480.0) / 2.0;

/// Puts candidates in the order the upstream agent lists them (`make_candidate`): it walks the
/// views 0..36 and keeps each neighbour where it first appears among the view's navigable
/// locations, which the simulator lists by `sqrt(rel_heading² + rel_elevation²)` from the
/// view centre (`Simulator::populateNavigable`). A neighbour appears in a view when its
/// horizontal direction is within [`SIM_HALF_HFOV`] of the view's heading, so the first views
/// are always in the bottom row; this is not the order of the closest views.
pub fn sort_by_discovery(cands: &mut [Candidate]) {
    let cos_half = SIM_HALF_HFOV.cos();
    let key = |c: &Candidate| -> (usize, f64) {
        (0..NUM_VIEWS)
            .find_map(|ix| {
                let dh = wrap_pi(c.heading - view_heading(ix));
                (dh.cos() >= cos_half).then(|| {
                    let de = c.elevation - view_elevation(ix);
                    (ix, (dh * dh + de * de).sqrt())
                })
            })
            .unwrap_or((NUM_VIEWS, 0.0))
    };
    cands.sort_by(|a, b| {
        let (ka, da) = key(a);
        let (kb, db) = key(b);
        ka.cmp(&kb).then(da.total_cmp(&db))
    });
}

/// A navigable neighbour as seen from a viewpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// Index of the neighbour in its scan.
    pub viewpoint: usize,
    /// Absolute heading and elevation of the direction to it, radians.
    pub heading: f64,
    pub elevation: f64,
    /// Euclidean distance, metres.
    pub distance: f64,
    /// The view (0..36) that sees it.
    pub view: usize,
}

impl Candidate {
    /// Heading relative to an agent facing `base_heading`, wrapped into (−π, π].
    pub fn rel_heading(&self, base_heading: f64) -> f64 {
        wrap_pi(self.heading - base_heading)
    }

    /// Elevation relative to an agent looking at `base_elevation`.
    pub fn rel_elevation(&self, base_elevation: f64) -> f64 {
        self.elevation - base_elevation
    }
}

/// Every navigable neighbour of `vp`, in ascending viewpoint-index order.
pub fn candidates(scan: &Scan, vp: usize) -> Vec<Candidate> {
    let here = scan.viewpoint(vp).pos;
    scan.neighbours(vp)
        .into_iter()
        .map(|n| {
            let there = scan.viewpoint(n).pos;
            let (heading, elevation) = heading_elevation(&here, &there);
            Candidate {
                viewpoint: n,
                heading,
                elevation,
                distance: nalgebra::distance(&here, &there),
                view: closest_view(heading, elevation),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn view_angles() {
        assert_eq!(view_heading(0), 0.0);
        assert!((view_heading(13) - PI / 6.0).abs() < 1e-12);
        assert!((view_elevation(5) + PI / 6.0).abs() < 1e-12);
        assert_eq!(view_elevation(12), 0.0);
        assert!((view_elevation(35) - PI / 6.0).abs() < 1e-12);
    }

    #[test]
    fn heading_is_clockwise_from_plus_y() {
        let o = Point3::origin();
        let (h, e) = heading_elevation(&o, &Point3::new(0.0, 1.0, 0.0));
        assert!(h.abs() < 1e-12 && e.abs() < 1e-12);
        let (h, _) = heading_elevation(&o, &Point3::new(1.0, 0.0, 0.0));
        assert!((h - PI / 2.0).abs() < 1e-12, "east is 90°");
        let (h, _) = heading_elevation(&o, &Point3::new(-1.0, 0.0, 0.0));
        assert!((h - 1.5 * PI).abs() < 1e-12, "west is 270°");
        let (_, e) = heading_elevation(&o, &Point3::new(1.0, 0.0, 1.0));
        assert!((e - PI / 4.0).abs() < 1e-12);
    }

    #[test]
    fn discovery_order_follows_the_first_view_not_the_closest() {
        let c = |heading_deg: f64, elevation_deg: f64| Candidate {
            viewpoint: 0,
            heading: heading_deg.to_radians(),
            elevation: elevation_deg.to_radians(),
            distance: 1.0,
            view: closest_view(heading_deg.to_radians(), elevation_deg.to_radians()),
        };
        // A: closest to view 13 (30°, level) but first seen in view 0 (within 40° of 0°).
        // B: closest to view 2 (60°, down) and first seen in view 1.
        let mut v = vec![c(60.0, -30.0), c(30.0, 0.0)];
        assert_eq!((v[0].view, v[1].view), (2, 13));
        sort_by_discovery(&mut v);
        assert_eq!(v[0].heading, 30f64.to_radians());
        // 350° is within 40° of view 0: seen there first, before a 20° neighbour that is
        // nearer view 0's centre only if both are in view 0 (then by angular distance).
        let mut w = vec![c(20.0, 0.0), c(350.0, -30.0)];
        sort_by_discovery(&mut w);
        assert_eq!(
            w[0].heading,
            350f64.to_radians(),
            "nearer view 0's centre (−30° row)"
        );
    }

    #[test]
    fn closest_view_picks_row_and_column() {
        assert_eq!(closest_view(0.0, 0.0), 12);
        assert_eq!(closest_view(PI / 2.0, 0.0), 15);
        assert_eq!(closest_view(PI / 2.0, -0.4), 3);
        assert_eq!(closest_view(PI / 2.0, 0.4), 27);
        // 350° wraps to the 0° column, not the 330° one.
        assert_eq!(closest_view(350f64.to_radians(), 0.0), 12);
        // Just either side of the boundary between two columns.
        assert_eq!(closest_view(14.9f64.to_radians(), 0.0), 12);
        assert_eq!(closest_view(15.1f64.to_radians(), 0.0), 13);
    }

    #[test]
    fn toy_candidates() {
        let s =
            crate::Scan::from_json(&crate::toy::json(), std::path::Path::new("t"), "t").unwrap();
        let b = s.index_of("b").unwrap();
        let c = s.candidates(b);
        let ids: Vec<&str> = c
            .iter()
            .map(|c| s.viewpoint(c.viewpoint).id.as_str())
            .collect();
        assert_eq!(ids, vec!["a", "c", "e"]);
        // b(3,0) → a(0,0) is west: 270°, view 12 + 9 = 21.
        assert!((c[0].heading - 1.5 * PI).abs() < 1e-12);
        assert_eq!(c[0].view, 21);
        // b → c(3,4) is north: view 12, 4 m.
        assert_eq!(c[1].view, 12);
        assert!((c[1].distance - 4.0).abs() < 1e-12);
        // Facing east (90°), a is behind: relative heading ±180°, c is −90°.
        assert!((c[0].rel_heading(PI / 2.0).abs() - PI).abs() < 1e-12);
        assert!((c[1].rel_heading(PI / 2.0) + PI / 2.0).abs() < 1e-12);
    }
}
