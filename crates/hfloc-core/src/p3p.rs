//! Lambda Twist P3P (Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust
//! Perspective Three Point (P3P) Solver", ECCV 2018).
//!
//! Unknowns are the depths `Λ = (λ1, λ2, λ3)` along the three bearings `y_i`. The law of
//! cosines gives three quadrics `Λᵀ M_ij Λ = a_ij` (squared world distances). Two
//! homogeneous conics `D1 = a23 M12 - a12 M23`, `D2 = a23 M13 - a13 M23` share the solution
//! directions. The paper's key step: pick `γ` with `det(D1 + γ D2) = 0` (one root of a
//! cubic); `D0 = D1 + γ D2` is then a degenerate conic, a pair of lines through every
//! intersection point, found from its eigen-decomposition (closed form, since one
//! eigenvalue is known to be zero). Intersecting each line with one conic is a quadratic,
//! so at most four solutions come out without a quartic. Each solution's depths are
//! polished with a few Gauss-Newton steps on the three original equations, then the pose
//! follows from the two triangles by a linear map.
//!
//! This module follows the paper's structure but works projectively: each line is
//! parametrised by an orthonormal basis of its plane instead of solving for `λ1`, which
//! avoids divisions by small pivots, and when the cubic has several real roots the one
//! whose line pair is best conditioned is used.

use heapless::Vec as HVec;
use nalgebra::{Matrix2, Matrix3, Matrix3x2, Rotation3, UnitQuaternion, Vector3};

use crate::pose::Pose;

/// Gauss-Newton steps on the depths; the paper uses a handful, convergence is quadratic.
const REFINE_ITERATIONS: usize = 5;
/// A polished solution must satisfy each distance equation to this relative accuracy;
/// rejects spurious candidates produced from a numerically clamped (imaginary) line pair.
const MAX_RELATIVE_RESIDUAL: f64 = 1e-6;

/// All real, positive-depth poses consistent with three bearing/point correspondences.
///
/// `bearings` are viewing rays in the camera frame (normalised here, so any positive
/// length works); `points` are the matching world points. `out` is cleared and receives up
/// to four world-to-camera poses. Degenerate input (coincident or collinear points,
/// parallel or zero bearings, non-finite values) yields no solutions. No allocation.
pub fn lambda_twist(
    bearings: &[Vector3<f64>; 3],
    points: &[Vector3<f64>; 3],
    out: &mut HVec<Pose, 4>,
) {
    out.clear();
    let mut depths: HVec<Vector3<f64>, 4> = HVec::new();
    let Some(problem) = Problem::new(bearings, points) else {
        return;
    };
    problem.solve_depths(&mut depths);
    for lambda in &depths {
        if let Some(pose) = problem.pose_from_depths(lambda) {
            // Capacity 4 equals the maximum number of depth solutions.
            let _ = out.push(pose);
        }
    }
}

/// Precomputed quantities of one P3P instance.
struct Problem {
    y: [Vector3<f64>; 3],
    x: [Vector3<f64>; 3],
    /// `b_ij = -2 y_i·y_j` for (12, 13, 23).
    b: [f64; 3],
    /// Squared world distances `a_ij` for (12, 13, 23).
    a: [f64; 3],
    /// Inverse of `[d12, d13, d12 × d13]` (world triangle frame).
    world_frame_inverse: Matrix3<f64>,
}

/// Index pairs of the three distance equations, in the order of `Problem::a` / `b`.
const PAIRS: [(usize, usize); 3] = [(0, 1), (0, 2), (1, 2)];

impl Problem {
    fn new(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> Option<Self> {
        let mut y = [Vector3::zeros(); 3];
        for (dst, src) in y.iter_mut().zip(bearings) {
            let norm = src.norm();
            if !(norm.is_finite() && norm > 0.0) {
                return None;
            }
            *dst = src / norm;
        }
        if points.iter().any(|p| !p.iter().all(|v| v.is_finite())) {
            return None;
        }
        let x = *points;
        let mut a = [0.0; 3];
        let mut b = [0.0; 3];
        for (k, &(i, j)) in PAIRS.iter().enumerate() {
            a[k] = (x[i] - x[j]).norm_squared();
            b[k] = -2.0 * y[i].dot(&y[j]);
            // Parallel bearings carry no angular constraint.
            if 1.0 - y[i].dot(&y[j]).abs() < 1e-15 {
                return None;
            }
        }
        let scale = a.iter().fold(0.0_f64, |m, &v| m.max(v));
        if scale <= 0.0 || a.iter().any(|&v| v <= 1e-24 * scale) {
            return None;
        }
        let d12 = x[0] - x[1];
        let d13 = x[0] - x[2];
        let normal = d12.cross(&d13);
        // Collinear world points leave the rotation about their line undetermined.
        if normal.norm_squared() <= 1e-20 * scale * scale {
            return None;
        }
        let world_frame_inverse = Matrix3::from_columns(&[d12, d13, normal]).try_inverse()?;
        Some(Self {
            y,
            x,
            b,
            a,
            world_frame_inverse,
        })
    }

    /// `M_ij` of the paper: `Λᵀ M_ij Λ = λi² + λj² + b_ij λi λj`.
    fn quadric(&self, pair: usize) -> Matrix3<f64> {
        let (i, j) = PAIRS[pair];
        let mut m = Matrix3::zeros();
        m[(i, i)] = 1.0;
        m[(j, j)] = 1.0;
        m[(i, j)] = 0.5 * self.b[pair];
        m[(j, i)] = 0.5 * self.b[pair];
        m
    }

    fn residuals(&self, lambda: &Vector3<f64>) -> Vector3<f64> {
        let mut r = Vector3::zeros();
        for (k, &(i, j)) in PAIRS.iter().enumerate() {
            let (li, lj) = (lambda[i], lambda[j]);
            r[k] = li * li + lj * lj + self.b[k] * li * lj - self.a[k];
        }
        r
    }

    fn solve_depths(&self, depths: &mut HVec<Vector3<f64>, 4>) {
        let [a12, a13, a23] = self.a;
        let m12 = self.quadric(0);
        let m13 = self.quadric(1);
        let m23 = self.quadric(2);
        let d1 = m12 * a23 - m23 * a12;
        let d2 = m13 * a23 - m23 * a13;

        let Some(degenerate) = best_degenerate_member(&d1, &d2) else {
            return;
        };
        let DegenerateConic {
            eigenvectors: e,
            slope,
        } = degenerate;

        // A double line (slope 0) is one line, not two.
        let signs: &[f64] = if slope > 0.0 { &[1.0, -1.0] } else { &[1.0] };
        for &sign in signs {
            // Points on the line: Λ = α e3 + β (±s e1 + e2) / |·|.
            let along = (e[0] * (sign * slope) + e[1]).normalize();
            let basis = Matrix3x2::from_columns(&[e[2], along]);
            let q1 = basis.transpose() * d1 * basis;
            let q2 = basis.transpose() * d2 * basis;
            // On the line D1 + γ D2 vanishes, so q1 and q2 are proportional: intersect
            // with whichever conic is numerically larger there.
            let q = if q1.norm() >= q2.norm() { q1 } else { q2 };
            let mut dirs: HVec<(f64, f64), 2> = HVec::new();
            line_conic_intersections(&q, &mut dirs);
            for &(alpha, beta) in &dirs {
                let dir = basis * nalgebra::Vector2::new(alpha, beta);
                if let Some(lambda) = self.scale_and_polish(&dir, [&m12, &m13, &m23]) {
                    let _ = depths.push(lambda);
                }
            }
        }
    }

    /// Fixes the projective scale of a solution direction from the best-conditioned
    /// distance equation, picks the sign with positive depths, and polishes it.
    fn scale_and_polish(
        &self,
        dir: &Vector3<f64>,
        quadrics: [&Matrix3<f64>; 3],
    ) -> Option<Vector3<f64>> {
        let dir = dir.normalize();
        let mut best = (0.0, 0usize);
        for (k, m) in quadrics.iter().enumerate() {
            let value = (dir.transpose() * *m * dir)[0];
            if value > best.0 {
                best = (value, k);
            }
        }
        if best.0 <= 0.0 {
            return None;
        }
        let mut lambda = dir * (self.a[best.1] / best.0).sqrt();
        if lambda.sum() < 0.0 {
            lambda = -lambda;
        }
        let lambda = self.gauss_newton(lambda);
        if !lambda.iter().all(|&l| l > 0.0 && l.is_finite()) {
            return None;
        }
        let r = self.residuals(&lambda);
        let ok = (0..3).all(|k| r[k].abs() <= MAX_RELATIVE_RESIDUAL * self.a[k]);
        ok.then_some(lambda)
    }

    /// Newton steps on the three distance equations; keeps the best iterate.
    fn gauss_newton(&self, mut lambda: Vector3<f64>) -> Vector3<f64> {
        let [b12, b13, b23] = self.b;
        let mut r = self.residuals(&lambda);
        let mut cost = r.norm_squared();
        for _ in 0..REFINE_ITERATIONS {
            if cost == 0.0 {
                break;
            }
            let (l1, l2, l3) = (lambda[0], lambda[1], lambda[2]);
            let jacobian = Matrix3::new(
                2.0 * l1 + b12 * l2,
                2.0 * l2 + b12 * l1,
                0.0,
                2.0 * l1 + b13 * l3,
                0.0,
                2.0 * l3 + b13 * l1,
                0.0,
                2.0 * l2 + b23 * l3,
                2.0 * l3 + b23 * l2,
            );
            let Some(inverse) = jacobian.try_inverse() else {
                break;
            };
            let candidate = lambda - inverse * r;
            let candidate_r = self.residuals(&candidate);
            let candidate_cost = candidate_r.norm_squared();
            if candidate_cost.is_nan() || candidate_cost >= cost {
                break;
            }
            lambda = candidate;
            r = candidate_r;
            cost = candidate_cost;
        }
        lambda
    }

    /// The rigid transform taking the world triangle onto the camera-frame triangle.
    fn pose_from_depths(&self, lambda: &Vector3<f64>) -> Option<Pose> {
        let p = [
            self.y[0] * lambda[0],
            self.y[1] * lambda[1],
            self.y[2] * lambda[2],
        ];
        let e12 = p[0] - p[1];
        let e13 = p[0] - p[2];
        let camera_frame = Matrix3::from_columns(&[e12, e13, e12.cross(&e13)]);
        // Exact depths preserve all side lengths, so this linear map is a rotation.
        let r = camera_frame * self.world_frame_inverse;
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let rotation = UnitQuaternion::new_normalize(q.into_inner());
        let centroid_cam = (p[0] + p[1] + p[2]) / 3.0;
        let centroid_world = (self.x[0] + self.x[1] + self.x[2]) / 3.0;
        let pose = Pose::new(rotation, centroid_cam - rotation * centroid_world);
        pose.is_finite().then_some(pose)
    }
}

/// A rank-2 conic `σ1 e1e1ᵀ + σ2 e2e2ᵀ` with `σ2/σ1 = -slope²`: lines `(e1 ∓ slope e2)·Λ = 0`.
struct DegenerateConic {
    /// Eigenvectors ordered by decreasing |eigenvalue|; the last spans the null space.
    eigenvectors: [Vector3<f64>; 3],
    slope: f64,
}

/// Finds the degenerate members of the pencil spanned by `d1` and `d2` and returns the one
/// that is most clearly a pair of real lines, or `None` if every member is a pair of
/// complex lines (then no real solution exists).
fn best_degenerate_member(d1: &Matrix3<f64>, d2: &Matrix3<f64>) -> Option<DegenerateConic> {
    let [c0, c1, c2, c3] = pencil_determinant_coefficients(d1, d2);
    let mut roots: HVec<f64, 3> = HVec::new();
    // Solve in whichever of γ (D1 + γD2) or μ (μD1 + D2) keeps the leading coefficient
    // largest, so a (nearly) singular D2 is handled as a root at μ ≈ 0.
    let solve_in_gamma = c3.abs() >= c0.abs();
    if solve_in_gamma {
        real_cubic_roots(c3, c2, c1, c0, &mut roots);
    } else {
        real_cubic_roots(c0, c1, c2, c3, &mut roots);
    }
    // Rank the candidates by their two non-zero eigenvalues, which for a singular
    // symmetric matrix follow from the trace and the sum of principal 2x2 minors alone.
    let mut best: Option<(f64, f64, Matrix3<f64>)> = None;
    for &root in &roots {
        let d0 = if solve_in_gamma {
            d1 + d2 * root
        } else {
            d1 * root + d2
        };
        let trace = d0.trace();
        let minors = d0[(0, 0)] * d0[(1, 1)] - d0[(0, 1)] * d0[(1, 0)] + d0[(0, 0)] * d0[(2, 2)]
            - d0[(0, 2)] * d0[(2, 0)]
            + d0[(1, 1)] * d0[(2, 2)]
            - d0[(1, 2)] * d0[(2, 1)];
        // σ² - trace σ + minors = 0; take the larger-magnitude root without cancellation.
        let discriminant = (trace * trace - 4.0 * minors).max(0.0);
        let sigma1 = 0.5
            * (trace
                + discriminant
                    .sqrt()
                    .copysign(if trace >= 0.0 { 1.0 } else { -1.0 }));
        if !sigma1.is_finite() || sigma1 == 0.0 {
            continue;
        }
        // -σ2/σ1 with σ2 = minors/σ1: positive for a real line pair, 1 when perpendicular.
        let quality = -minors / (sigma1 * sigma1);
        if quality.is_nan() || best.as_ref().is_some_and(|(q, _, _)| *q >= quality) {
            continue;
        }
        best = Some((quality, sigma1, d0));
    }
    // A clearly positive ratio means complex lines; tiny positives are rounding of a
    // double line and are kept (clamped to slope 0).
    let (quality, sigma1, d0) = best.filter(|(q, _, _)| *q > -1e-9)?;
    let e1 = null_vector(&(d0 - Matrix3::identity() * sigma1))?;
    // The null space of D0 is orthogonal to e1; if D0 has rank one any such vector works.
    let e3 = null_vector(&d0)
        .map(|v| v - e1 * e1.dot(&v))
        .filter(|v| v.norm_squared() > 1e-12)
        .map_or_else(|| any_orthogonal(&e1), |v| v.normalize());
    let e2 = e3.cross(&e1);
    Some(DegenerateConic {
        eigenvectors: [e1, e2, e3],
        slope: quality.max(0.0).sqrt(),
    })
}

/// Unit vector spanning the null space of a (numerically) rank-2 matrix: the largest
/// cross product of two of its rows.
fn null_vector(m: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let rows = [
        m.row(0).transpose(),
        m.row(1).transpose(),
        m.row(2).transpose(),
    ];
    let candidates = [
        rows[0].cross(&rows[1]),
        rows[0].cross(&rows[2]),
        rows[1].cross(&rows[2]),
    ];
    let best = candidates
        .iter()
        .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))?;
    let norm = best.norm();
    (norm > 0.0 && norm.is_finite()).then(|| best / norm)
}

/// Some unit vector orthogonal to the unit vector `v`.
fn any_orthogonal(v: &Vector3<f64>) -> Vector3<f64> {
    let helper = if v.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    v.cross(&helper).normalize()
}

/// Coefficients `[c0, c1, c2, c3]` of `det(A + γB) = c0 + c1 γ + c2 γ² + c3 γ³`, from
/// multilinearity of the determinant in the columns.
fn pencil_determinant_coefficients(a: &Matrix3<f64>, b: &Matrix3<f64>) -> [f64; 4] {
    let det = |c0: Vector3<f64>, c1: Vector3<f64>, c2: Vector3<f64>| c0.dot(&c1.cross(&c2));
    let (a0, a1, a2) = (
        a.column(0).into_owned(),
        a.column(1).into_owned(),
        a.column(2).into_owned(),
    );
    let (b0, b1, b2) = (
        b.column(0).into_owned(),
        b.column(1).into_owned(),
        b.column(2).into_owned(),
    );
    [
        det(a0, a1, a2),
        det(b0, a1, a2) + det(a0, b1, a2) + det(a0, a1, b2),
        det(a0, b1, b2) + det(b0, a1, b2) + det(b0, b1, a2),
        det(b0, b1, b2),
    ]
}

/// Real roots of `c3 x³ + c2 x² + c1 x + c0` (requires `c3 != 0`), each polished by Newton.
fn real_cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64, roots: &mut HVec<f64, 3>) {
    roots.clear();
    if c3 == 0.0 || !(c3.is_finite() && c2.is_finite() && c1.is_finite() && c0.is_finite()) {
        return;
    }
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    // Depressed cubic t³ + p t + q with x = t - a/3.
    let shift = a / 3.0;
    let p = b - a * a / 3.0;
    let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
    let discriminant = 0.25 * q * q + p * p * p / 27.0;
    if discriminant > 0.0 || p >= 0.0 {
        // One real root; the form avoids cancellation between the two cube roots.
        let sqrt_disc = discriminant.max(0.0).sqrt();
        let big = -(0.5 * q.abs() + sqrt_disc).cbrt() * if q >= 0.0 { 1.0 } else { -1.0 };
        let t = if big != 0.0 {
            big - p / (3.0 * big)
        } else {
            0.0
        };
        let _ = roots.push(t - shift);
    } else {
        let radius = 2.0 * (-p / 3.0).sqrt();
        let cos_arg = (1.5 * q / p * (-3.0 / p).sqrt()).clamp(-1.0, 1.0);
        let phi = cos_arg.acos() / 3.0;
        for k in 0..3 {
            let t = radius * (phi - 2.0 * core::f64::consts::PI * f64::from(k) / 3.0).cos();
            let _ = roots.push(t - shift);
        }
    }
    for root in roots.iter_mut() {
        for _ in 0..3 {
            let x = *root;
            let f = ((c3 * x + c2) * x + c1) * x + c0;
            let df = (3.0 * c3 * x + 2.0 * c2) * x + c1;
            if df == 0.0 {
                break;
            }
            let next = x - f / df;
            let f_next = ((c3 * next + c2) * next + c1) * next + c0;
            if f_next.is_nan() || f_next.abs() >= f.abs() {
                break;
            }
            *root = next;
        }
    }
}

/// Directions `(α, β)` with `[α β] q [α β]ᵀ = 0` (a line meeting a conic), stable form.
fn line_conic_intersections(q: &Matrix2<f64>, dirs: &mut HVec<(f64, f64), 2>) {
    let (p, r, s) = (q[(0, 0)], 0.5 * (q[(0, 1)] + q[(1, 0)]), q[(1, 1)]);
    let scale = p.abs().max(r.abs()).max(s.abs());
    if scale.is_nan() || scale <= 0.0 {
        // The whole line lies on the conic: a degenerate configuration.
        return;
    }
    let mut discriminant = r * r - p * s;
    if discriminant < 0.0 {
        if discriminant < -1e-12 * scale * scale {
            return;
        }
        // Tangency perturbed by rounding.
        discriminant = 0.0;
    }
    let h = -(r + discriminant
        .sqrt()
        .copysign(if r >= 0.0 { 1.0 } else { -1.0 }));
    if h.abs() <= 1e-300 {
        // Double root with r = 0 and p·s = 0.
        let _ = dirs.push(if p.abs() < s.abs() {
            (1.0, 0.0)
        } else {
            (0.0, 1.0)
        });
        return;
    }
    let _ = dirs.push((h, p));
    if discriminant > 0.0 {
        let _ = dirs.push((s, h));
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::rng::Rng;
    use nalgebra::Point3;

    fn random_rotation(rng: &mut Rng) -> UnitQuaternion<f64> {
        let axis = Vector3::new(
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
        );
        UnitQuaternion::from_scaled_axis(axis.normalize() * rng.uniform(0.0, core::f64::consts::PI))
    }

    /// A random camera and three world points in front of it, spread over a 60° field.
    fn random_instance(rng: &mut Rng) -> (Pose, [Vector3<f64>; 3], [Vector3<f64>; 3]) {
        let pose = Pose::from_rotation_and_center(
            random_rotation(rng),
            &Point3::new(
                rng.uniform(-10.0, 10.0),
                rng.uniform(-10.0, 10.0),
                rng.uniform(-10.0, 10.0),
            ),
        );
        let inverse = pose.inverse();
        let mut bearings = [Vector3::zeros(); 3];
        let mut points = [Vector3::zeros(); 3];
        for k in 0..3 {
            let p_cam = Vector3::new(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), 1.0)
                * rng.uniform(1.0, 20.0);
            bearings[k] = p_cam.normalize();
            points[k] = inverse.transform_vector(&p_cam);
        }
        (pose, bearings, points)
    }

    fn pose_distance(a: &Pose, b: &Pose) -> (f64, f64) {
        let rot = (a.rotation_matrix().matrix() - b.rotation_matrix().matrix()).norm();
        let trans = (a.translation - b.translation).norm() / (1.0 + b.translation.norm());
        (rot, trans)
    }

    /// Every returned pose must map each world point onto its bearing, in front.
    fn assert_consistent(
        pose: &Pose,
        bearings: &[Vector3<f64>; 3],
        points: &[Vector3<f64>; 3],
        tol: f64,
    ) {
        for k in 0..3 {
            let p = pose.transform_vector(&points[k]);
            assert!(p.z > 0.0 || p.dot(&bearings[k]) > 0.0);
            let angle = p.normalize().cross(&bearings[k]).norm();
            assert!(angle < tol, "solution off its bearing by {angle}");
        }
    }

    #[test]
    fn true_pose_is_among_the_solutions_for_many_random_configurations() {
        let mut rng = Rng::new(2018);
        let mut out = HVec::new();
        let mut worst = (0.0_f64, 0.0_f64);
        let trials = 20_000;
        for _ in 0..trials {
            let (truth, bearings, points) = random_instance(&mut rng);
            lambda_twist(&bearings, &points, &mut out);
            assert!(!out.is_empty());
            let best = out
                .iter()
                .map(|p| pose_distance(p, &truth))
                .min_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)))
                .unwrap();
            worst = (worst.0.max(best.0), worst.1.max(best.1));
            for pose in &out {
                assert_consistent(pose, &bearings, &points, 1e-7);
            }
        }
        assert!(
            worst.0 < 1e-9 && worst.1 < 1e-9,
            "worst rotation/translation error {worst:?}"
        );
    }

    /// Independent reference: walk λ1 over its feasible range, solve the 12 and 13
    /// equations for λ2 and λ3 in closed form (up to four branches), and bracket sign
    /// changes of the 23 equation. Returns the poses of all roots found.
    fn brute_force_depths(
        bearings: &[Vector3<f64>; 3],
        points: &[Vector3<f64>; 3],
    ) -> Vec<Vector3<f64>> {
        let c12 = bearings[0].dot(&bearings[1]);
        let c13 = bearings[0].dot(&bearings[2]);
        let c23 = bearings[1].dot(&bearings[2]);
        let a12 = (points[0] - points[1]).norm_squared();
        let a13 = (points[0] - points[2]).norm_squared();
        let a23 = (points[1] - points[2]).norm_squared();
        // λj = λ1 c ± sqrt(a - λ1² (1 - c²)) solves λ1² + λj² - 2 c λ1 λj = a.
        let branch = |l1: f64, c: f64, a: f64, sign: f64| -> Option<f64> {
            let disc = a - l1 * l1 * (1.0 - c * c);
            if disc < 0.0 {
                return None;
            }
            let l = l1 * c + sign * disc.sqrt();
            (l > 0.0).then_some(l)
        };
        let f = |l1: f64, s2: f64, s3: f64| -> Option<(f64, f64, f64)> {
            let l2 = branch(l1, c12, a12, s2)?;
            let l3 = branch(l1, c13, a13, s3)?;
            Some((l2 * l2 + l3 * l3 - 2.0 * c23 * l2 * l3 - a23, l2, l3))
        };
        let max_l1 = (a12 / (1.0 - c12 * c12))
            .sqrt()
            .min((a13 / (1.0 - c13 * c13)).sqrt());
        let steps = 40_000;
        let mut found = Vec::new();
        for &s2 in &[1.0, -1.0] {
            for &s3 in &[1.0, -1.0] {
                let mut previous: Option<(f64, f64)> = None;
                for i in 0..=steps {
                    let l1 = max_l1 * f64::from(i) / f64::from(steps);
                    let current = f(l1, s2, s3).map(|(v, _, _)| (l1, v));
                    if let (Some((lo, vlo)), Some((hi, vhi))) = (previous, current)
                        && vlo.signum() != vhi.signum()
                    {
                        let (mut lo, mut hi, mut vlo) = (lo, hi, vlo);
                        for _ in 0..200 {
                            let mid = 0.5 * (lo + hi);
                            let Some((vmid, _, _)) = f(mid, s2, s3) else {
                                break;
                            };
                            if vmid.signum() == vlo.signum() {
                                lo = mid;
                                vlo = vmid;
                            } else {
                                hi = mid;
                            }
                        }
                        if let Some((_, l2, l3)) = f(0.5 * (lo + hi), s2, s3) {
                            found.push(Vector3::new(0.5 * (lo + hi), l2, l3));
                        }
                    }
                    previous = current;
                }
            }
        }
        found
    }

    #[test]
    fn every_real_solution_is_recovered_compared_with_brute_force() {
        let mut rng = Rng::new(77);
        let mut out = HVec::new();
        let mut multi_solution_cases = 0;
        for _ in 0..300 {
            let (_, bearings, points) = random_instance(&mut rng);
            lambda_twist(&bearings, &points, &mut out);
            let reference = brute_force_depths(&bearings, &points);
            if reference.len() > 1 {
                multi_solution_cases += 1;
            }
            // The brute-force search may miss near-double roots but never invents one, so
            // every root it finds must be among Lambda Twist's solutions.
            for depths in &reference {
                let camera_point = bearings[0] * depths[0];
                let matched = out.iter().any(|pose| {
                    let p = pose.transform_vector(&points[0]);
                    (p - camera_point).norm() < 1e-5 * (1.0 + depths[0])
                });
                assert!(
                    matched,
                    "brute-force root {depths:?} missing from {} solutions",
                    out.len()
                );
            }
            assert!(out.len() >= reference.len().min(4));
            for pose in &out {
                assert_consistent(pose, &bearings, &points, 1e-7);
            }
        }
        // The random scenes must actually exercise the multi-solution case.
        assert!(multi_solution_cases > 20, "{multi_solution_cases}");
    }

    #[test]
    fn four_solution_configuration_returns_four_poses() {
        // Four real solutions are rare; search the random instances for one and check it
        // against the brute-force reference.
        let mut rng = Rng::new(5);
        let mut out = HVec::new();
        let mut seen_four = false;
        for _ in 0..5000 {
            let (_, bearings, points) = random_instance(&mut rng);
            lambda_twist(&bearings, &points, &mut out);
            if out.len() == 4 {
                seen_four = true;
                let reference = brute_force_depths(&bearings, &points);
                assert_eq!(reference.len(), 4);
                break;
            }
        }
        assert!(seen_four);
    }

    #[test]
    fn degenerate_input_gives_no_solution() {
        let mut out = HVec::new();
        let bearings = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.1, 0.0, 1.0),
            Vector3::new(0.0, 0.1, 1.0),
        ];
        let collinear = [
            Vector3::new(0.0, 0.0, 5.0),
            Vector3::new(1.0, 0.0, 5.0),
            Vector3::new(2.0, 0.0, 5.0),
        ];
        lambda_twist(&bearings, &collinear, &mut out);
        assert!(out.is_empty());
        let coincident = [
            Vector3::new(0.0, 0.0, 5.0),
            Vector3::new(0.0, 0.0, 5.0),
            Vector3::new(1.0, 0.0, 5.0),
        ];
        lambda_twist(&bearings, &coincident, &mut out);
        assert!(out.is_empty());
        let good = [
            Vector3::new(0.0, 0.0, 5.0),
            Vector3::new(0.5, 0.0, 5.0),
            Vector3::new(0.0, 0.5, 5.0),
        ];
        let parallel = [bearings[0], bearings[0], bearings[2]];
        lambda_twist(&parallel, &good, &mut out);
        assert!(out.is_empty());
        let zero = [Vector3::zeros(), bearings[1], bearings[2]];
        lambda_twist(&zero, &good, &mut out);
        assert!(out.is_empty());
        let nan = [Vector3::new(f64::NAN, 0.0, 5.0), good[1], good[2]];
        lambda_twist(&bearings, &nan, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn output_is_cleared_and_unnormalised_bearings_work() {
        let mut out = HVec::new();
        let mut rng = Rng::new(99);
        let (truth, bearings, points) = random_instance(&mut rng);
        lambda_twist(&bearings, &points, &mut out);
        let first_count = out.len();
        let scaled = [bearings[0] * 3.0, bearings[1] * 0.2, bearings[2] * 10.0];
        lambda_twist(&scaled, &points, &mut out);
        assert_eq!(out.len(), first_count);
        assert!(
            out.iter()
                .any(|p| p.rotation_error_deg(&truth) < 1e-7 && p.position_error(&truth) < 1e-7)
        );
    }

    #[test]
    fn cubic_roots_are_found() {
        let mut roots = HVec::new();
        // (x-1)(x-2)(x+3) = x³ - 7x + 6
        real_cubic_roots(1.0, 0.0, -7.0, 6.0, &mut roots);
        let mut r: Vec<f64> = roots.iter().copied().collect();
        r.sort_by(f64::total_cmp);
        assert_eq!(r.len(), 3);
        for (got, want) in r.iter().zip([-3.0, 1.0, 2.0]) {
            assert!((got - want).abs() < 1e-12);
        }
        // (x-2)(x²+1) = x³ - 2x² + x - 2: one real root.
        real_cubic_roots(2.0, -4.0, 2.0, -4.0, &mut roots);
        assert_eq!(roots.len(), 1);
        assert!((roots[0] - 2.0).abs() < 1e-12);
    }
}
