//! Smooth trajectories: polylines through lattice nodes with rounded corners, sampled densely and
//! parametrised by arc length. Heading is the direction of the tangent, estimated over ±0.5 m so
//! it changes continuously through corners.

/// A planar path in (n, e) metres, parametrised by arc length.
#[derive(Clone, Debug)]
pub struct Path {
    pts: Vec<[f64; 2]>,
    cum: Vec<f64>,
}

const STEP: f64 = 0.25;

impl Path {
    /// A path through the given points as they are (at least two distinct points).
    pub fn from_points(pts: Vec<[f64; 2]>) -> Path {
        let mut cum = Vec::with_capacity(pts.len());
        let mut s = 0.0;
        for (i, p) in pts.iter().enumerate() {
            if i > 0 {
                s += dist(pts[i - 1], *p);
            }
            cum.push(s);
        }
        Path { pts, cum }
    }

    /// A polyline through `nodes` whose corners are replaced by quadratic Bézier turns that start
    /// `radius` metres before each corner; `closed` also rounds the corner at the first node (the
    /// path then starts and ends mid-way into the first edge).
    pub fn rounded(nodes: &[[f64; 2]], radius: f64, closed: bool) -> Path {
        let mut nodes: Vec<[f64; 2]> = nodes.to_vec();
        nodes.dedup();
        if closed {
            if nodes.first() == nodes.last() {
                nodes.pop();
            }
            // Start half-way along the first edge so that every node is an interior corner.
            let mid = lerp(nodes[0], nodes[1], 0.5);
            let mut cyc = vec![mid];
            cyc.extend_from_slice(&nodes[1..]);
            cyc.push(nodes[0]);
            cyc.push(mid);
            nodes = cyc;
        }
        let mut pts = vec![nodes[0]];
        for k in 1..nodes.len() {
            let (a, p) = (nodes[k - 1], nodes[k]);
            let turn_next = k + 1 < nodes.len() && !collinear(a, p, nodes[k + 1]);
            let start = *pts.last().unwrap_or(&a);
            let len_in = dist(a, p);
            let r = radius.min(0.45 * len_in);
            let end_line = if turn_next { lerp(p, a, r / len_in) } else { p };
            push_line(&mut pts, start, end_line);
            if turn_next {
                let b = nodes[k + 1];
                let r2 = radius.min(0.45 * dist(p, b));
                let exit = lerp(p, b, r2 / dist(p, b));
                let n = ((r + r2) / STEP).ceil().max(2.0) as usize;
                for i in 1..=n {
                    let t = i as f64 / n as f64;
                    let q0 = lerp(end_line, p, t);
                    let q1 = lerp(p, exit, t);
                    pts.push(lerp(q0, q1, t));
                }
            }
        }
        Path::from_points(pts)
    }

    /// Total arc length, metres.
    pub fn length(&self) -> f64 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// Position at arc length `s`; beyond the ends the path continues straight along the end
    /// segment (so INS pre- and post-roll have a well-defined pose).
    pub fn position(&self, s: f64) -> [f64; 2] {
        let n = self.pts.len();
        let seg = match self.cum.partition_point(|&c| c <= s) {
            0 => 0,
            i if i >= n => n - 2,
            i => i - 1,
        };
        let (c0, c1) = (self.cum[seg], self.cum[seg + 1]);
        let t = if c1 > c0 { (s - c0) / (c1 - c0) } else { 0.0 };
        lerp(self.pts[seg], self.pts[seg + 1], t)
    }

    /// Position and heading (radians from north towards east) at arc length `s`.
    pub fn pose(&self, s: f64) -> ([f64; 2], f64) {
        let (a, b) = (self.position(s - 0.5), self.position(s + 0.5));
        (self.position(s), (b[1] - a[1]).atan2(b[0] - a[0]))
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn lerp(a: [f64; 2], b: [f64; 2], t: f64) -> [f64; 2] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
}

fn collinear(a: [f64; 2], p: [f64; 2], b: [f64; 2]) -> bool {
    let cross = (p[0] - a[0]) * (b[1] - p[1]) - (p[1] - a[1]) * (b[0] - p[0]);
    cross.abs() < 1e-9
}

fn push_line(pts: &mut Vec<[f64; 2]>, from: [f64; 2], to: [f64; 2]) {
    let n = (dist(from, to) / STEP).ceil().max(1.0) as usize;
    for i in 1..=n {
        pts.push(lerp(from, to, i as f64 / n as f64));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_path_length_and_heading() {
        let p = Path::rounded(&[[0.0, 0.0], [0.0, 10.0], [0.0, 20.0]], 3.0, false);
        assert!((p.length() - 20.0).abs() < 1e-9);
        let (pos, yaw) = p.pose(5.0);
        assert!((pos[1] - 5.0).abs() < 1e-9 && pos[0].abs() < 1e-12);
        // Heading east = +90°.
        assert!((yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        // Extrapolation past the end continues straight.
        assert!((p.position(22.0)[1] - 22.0).abs() < 1e-9);
    }

    #[test]
    fn rounded_square_loop_is_closed_and_turns_smoothly() {
        let sq = [[0.0, 0.0], [0.0, 40.0], [40.0, 40.0], [40.0, 0.0]];
        let p = Path::rounded(&sq, 5.0, true);
        let (a, b) = (p.position(0.0), p.position(p.length()));
        assert!(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() < 1e-9);
        // Each corner replaces 10 m of right angle by a shorter curve: 160 m > L > 160 − 4·(10 − π·5/2·0.9).
        assert!(p.length() < 160.0 && p.length() > 150.0, "{}", p.length());
        // Heading changes by < 10° per 0.5 m everywhere (no kinks).
        let mut s = 0.5;
        while s < p.length() - 0.5 {
            let d = p.pose(s + 0.5).1 - p.pose(s).1;
            let d =
                (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            assert!(d.abs() < 10f64.to_radians(), "kink at {s}: {d}");
            s += 0.5;
        }
    }
}
