//! Solvers against analytic fields, the loss decomposition, and the convergence theorems
//! (2: fixed proxy, 3: proxy switching, 1: SO(3) blocks) on random network stand-ins.

use burn::tensor::{Device, Tensor};
use msfm_flow::tensor::{matrix, projectors, to_host};
use msfm_flow::*;
use msfm_geometry::{
    AffineProxyAtlas, AtlasConfig, Geometry, ProxyGeometry, RankRule, RotationBlocks, Selector,
};

use msfm_testkit::device;

/// Deterministic pseudo-random values in [-1, 1).
fn values(count: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..count)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

struct Decay;
impl VelocityField for Decay {
    fn velocity(&self, _t: f64, x: &[f64]) -> Result<Vec<f64>, FlowError> {
        Ok(x.iter().map(|v| -v).collect())
    }
}

#[test]
fn solvers_converge_at_their_order() {
    let error = |method, steps| {
        let solver = Solver::new(method, steps, TimeGrid::Flow { end: 1.0 }).unwrap();
        let x = solver.integrate(&Decay, vec![1.0], |_, _, _| {}).unwrap()[0];
        (x - (-1.0f64).exp()).abs()
    };
    for (method, order, steps) in
        [(StepRule::Euler, 1.0, 16), (StepRule::Midpoint, 2.0, 16), (StepRule::Rk4, 4.0, 16)]
    {
        let ratio = error(method, steps) / error(method, 2 * steps);
        let observed = ratio.log2();
        assert!((observed - order).abs() < 0.35, "{method:?}: observed order {observed}");
    }
}

#[test]
fn loss_decomposition_holds_numerically() {
    let device = device();
    let (rows, n) = (64, 13);
    let geometry = RotationBlocks::new(n, vec![3]).unwrap();
    let x = values(rows * n, 1);
    let frames = geometry.frames(&x, None).unwrap();
    let (w, u) = (values(rows * n, 2), values(rows * n, 3));
    let alpha: Vec<f64> = values(rows, 4).iter().map(|a| 1.0 + a.abs() * 5.0).collect();
    // ‖v − u‖² with v = Pw − αr, computed on the host in f64.
    let mut full = 0.0;
    for b in 0..rows {
        for i in 0..n {
            let pw: f64 =
                (0..n).map(|j| frames.projectors[b * n * n + i * n + j] * w[b * n + j]).sum();
            let v = pw - alpha[b] * frames.residuals[b * n + i];
            full += (v - u[b * n + i]).powi(2);
        }
    }
    full /= (rows * n) as f64;
    let weights = LossWeights::mean(rows);
    let parallel = parallel_loss(
        projectors(&frames.projectors, rows, n, &device),
        matrix(&w, rows, n, &device),
        matrix(&u, rows, n, &device),
        &weights,
    );
    let parallel = to_host(parallel).unwrap()[0];
    // The block-structured loss equals the dense one.
    let rotations = geometry.rotations(&x).unwrap();
    let blockwise = rotation_parallel_loss(
        Tensor::from_data(burn::tensor::TensorData::new(rotations, [rows, 3, 3]), &device),
        geometry.offsets(),
        matrix(&w, rows, n, &device),
        matrix(&u, rows, n, &device),
        &weights,
    );
    let blockwise = to_host(blockwise).unwrap()[0];
    assert!((blockwise - parallel).abs() < 1e-5 * parallel, "{blockwise} vs {parallel}");
    let normal =
        normal_residual(&geometry.normal_mismatch(&x, None, &u, &alpha).unwrap(), n, &weights);
    assert!((parallel + normal - full).abs() < 1e-4 * full, "{parallel} + {normal} vs {full}");
}

/// A linear stand-in network `w(x, t) = A x + t b` evaluated on the device, arbitrary and
/// non-tangent.
fn random_network(n: usize, seed: u64, scale: f64, device: &Device) -> impl Network {
    let a = matrix(&values(n * n, seed), n, n, device).mul_scalar(scale);
    let b = matrix(&values(n, seed + 1), 1, n, device);
    let device = device.clone();
    move |x: &[f64], t: f64| {
        let x = matrix(x, x.len() / n, n, &device);
        to_host(x.matmul(a.clone()) + b.clone().mul_scalar(t))
    }
}

fn ellipse_atlas(count: usize, rank: usize) -> AffineProxyAtlas {
    let pts: Vec<f64> = (0..count)
        .flat_map(|k| {
            let phi = -2.0 + 3.5 * k as f64 / count as f64;
            [2.0 * phi.cos(), phi.sin()]
        })
        .collect();
    AffineProxyAtlas::build(
        pts,
        2,
        None,
        &AtlasConfig { neighbours: 9, rank: RankRule::Fixed(rank), action_weight: 1.0 },
    )
    .unwrap()
}

fn sample(field: &dyn VelocityField, x0: &[f64], steps: usize) -> Vec<Vec<f64>> {
    let solver = Solver::new(StepRule::Rk4, steps, TimeGrid::Log { delta: 1e-6 }).unwrap();
    let mut states = Vec::new();
    solver.integrate(field, x0.to_vec(), |_, _, x| states.push(x.to_vec())).unwrap();
    states
}

#[test]
fn fixed_proxy_residual_contracts_as_theorem_2() {
    let device = device();
    // Two anchors whose only neighbour is each other share one line: a single fixed proxy.
    let fixed = AffineProxyAtlas::build(
        vec![0.3, -0.2, 1.1, 0.6],
        2,
        None,
        &AtlasConfig { neighbours: 1, rank: RankRule::Fixed(1), action_weight: 1.0 },
    )
    .unwrap();
    let geometry =
        ProxyGeometry { atlas: std::sync::Arc::new(fixed), selector: Selector::NearestAnchor };
    let schedule = ContractionSchedule::new(0.5, 1.0).unwrap();
    let x0 = values(32 * 2, 7).iter().map(|v| v * 3.0).collect::<Vec<_>>();
    let field =
        ManifoldStableField::new(random_network(2, 11, 2.0, &device), &geometry, schedule, None)
            .unwrap();
    let delta = 1e-6;
    let states = sample(&field, &x0, 40);
    let residual = |x: &[f64]| geometry.frames(x, None).unwrap().residual_norms();
    let (start, end) = (residual(&states[0]), residual(states.last().unwrap()));
    let bound = schedule.q_perp(1.0 - delta);
    for (s, e) in start.iter().zip(&end) {
        // RK4 on dr/dτ = −(α₀e^{−τ} + β) r overshoots the exact decay by well under 10% here.
        assert!(*e <= 1.1 * bound * s + 1e-12, "{e} > {bound} × {s}");
    }
}

#[test]
fn switching_proxies_still_converge_as_theorem_3() {
    let device = device();
    let geometry = ProxyGeometry {
        atlas: std::sync::Arc::new(ellipse_atlas(80, 1)),
        selector: Selector::MinResidual,
    };
    let schedule = ContractionSchedule::new(0.0, 1.0).unwrap();
    let x0 = values(64 * 2, 21).iter().map(|v| v * 2.5).collect::<Vec<_>>();
    let field =
        ManifoldStableField::new(random_network(2, 5, 0.5, &device), &geometry, schedule, None)
            .unwrap();
    // The theorem is about the continuous flow: a fine grid keeps RK4's stages on one proxy
    // for most steps.
    let states = sample(&field, &x0, 2000);
    let v_proxy = |x: &[f64]| -> Vec<f64> { geometry.frames(x, None).unwrap().residual_norms() };
    let start = v_proxy(&states[0]);
    let steps = states.len() - 1;
    let h = log_time(1.0 - 1e-6) / steps as f64;
    for (k, state) in states.iter().enumerate().skip(1) {
        let bound = (-(h * k as f64)).exp();
        for (s, e) in start.iter().zip(v_proxy(state)) {
            // The field jumps where the active proxy switches; RK4 stages straddling a switch
            // mix two tangent directions, an O(h) effect the continuous theorem does not have.
            assert!(e <= 1.1 * bound * s + h, "step {k}: {e} > {bound} × {s}");
        }
    }
    let last = v_proxy(states.last().unwrap());
    for e in last {
        assert!(e < 5e-6, "terminal off-proxy error {e}");
    }
}

#[test]
fn rotation_blocks_converge_to_so3_as_theorem_1() {
    let device = device();
    let n = 13;
    let geometry = RotationBlocks::new(n, vec![3]).unwrap();
    let schedule = ContractionSchedule::new(1.0, 1.0).unwrap();
    // Sources near the group, so the trajectory stays where the projection is smooth.
    let mut x0 = values(16 * n, 31).iter().map(|v| v * 0.3).collect::<Vec<_>>();
    for row in x0.chunks_mut(n) {
        for d in [3, 7, 11] {
            row[d] += 1.0;
        }
    }
    let field =
        ManifoldStableField::new(random_network(n, 41, 2.0, &device), &geometry, schedule, None)
            .unwrap();
    let states = sample(&field, &x0, 200);
    let distance = |x: &[f64]| geometry.frames(x, None).unwrap().residual_norms();
    let (start, end) = (distance(&states[0]), distance(states.last().unwrap()));
    let bound = schedule.q_perp(1.0 - 1e-6);
    for (s, e) in start.iter().zip(&end) {
        assert!(*e <= 1.1 * bound * s + 1e-12, "{e} > {bound} × {s}");
    }
}

#[test]
fn uploads_hold_the_values_burns_own_cast_gives() {
    // Ordinary values, ones that round to a tie, subnormals, overflow and NaN.
    let mut host = values(60, 7);
    host.extend([
        0.1,
        1.0 + f64::EPSILON,
        f64::from(f32::MAX) * 1.5,
        -1e300,
        1e-40,
        -1e-46,
        f64::NAN,
        0.0,
        -0.0,
        f64::INFINITY,
    ]);
    host.extend(std::iter::repeat_n(0.3, 2));
    let bits = |t: Tensor<2>| {
        t.into_data().try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    };
    for device in [device(), device().autodiff()] {
        let cast =
            Tensor::<2>::from_data(burn::tensor::TensorData::new(host.clone(), [8, 9]), &device);
        assert_eq!(bits(matrix(&host, 8, 9, &device)), bits(cast.clone()));
        let cube = projectors(&host, 8, 3, &device).reshape([8, 9]);
        assert_eq!(bits(cube), bits(cast));
    }
}
