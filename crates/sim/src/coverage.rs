//! Areas of convex polygons and of their intersections (Sutherland–Hodgman), for coverage.

use crate::vec2::Vec2;

/// Shoelace area of a polygon (positive for counter-clockwise vertices).
pub(crate) fn convex_area(poly: &[Vec2]) -> f64 {
    let n = poly.len();
    0.5 * (0..n).map(|i| poly[i].cross(poly[(i + 1) % n])).sum::<f64>()
}

/// Area of the intersection of two counter-clockwise convex polygons.
pub(crate) fn convex_intersection_area(subject: &[Vec2], clip: &[Vec2]) -> f64 {
    let mut output = subject.to_vec();
    let m = clip.len();
    for i in 0..m {
        if output.is_empty() {
            return 0.0;
        }
        let (a, b) = (clip[i], clip[(i + 1) % m]);
        let inside = |p: Vec2| (b - a).cross(p - a) >= 0.0;
        let input = std::mem::take(&mut output);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (pin, qin) = (inside(p), inside(q));
            if pin {
                output.push(p);
            }
            if pin != qin {
                let (dp, dq) = ((b - a).cross(p - a), (b - a).cross(q - a));
                output.push(p + (q - p) * (dp / (dp - dq)));
            }
        }
    }
    if output.len() < 3 { 0.0 } else { convex_area(&output).max(0.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x: f64, y: f64, s: f64) -> Vec<Vec2> {
        vec![Vec2::new(x, y), Vec2::new(x + s, y), Vec2::new(x + s, y + s), Vec2::new(x, y + s)]
    }

    #[test]
    fn overlaps_of_squares() {
        assert_eq!(convex_area(&square(0.0, 0.0, 2.0)), 4.0);
        assert!(
            (convex_intersection_area(&square(0.0, 0.0, 2.0), &square(1.0, 1.0, 2.0)) - 1.0).abs()
                < 1e-12
        );
        assert_eq!(convex_intersection_area(&square(0.0, 0.0, 1.0), &square(3.0, 3.0, 1.0)), 0.0);
        assert!(
            (convex_intersection_area(&square(0.0, 0.0, 4.0), &square(1.0, 1.0, 1.0)) - 1.0).abs()
                < 1e-12
        );
    }
}
