//! Generalised advantage estimation (Schulman et al. 2016), time-major
//! `[T][B]` slices as the rollout stores them.

/// Advantages and returns (= advantages + values).
///
/// `dones[t·B + b]` is 1 where env b's episode ended at step t (after its
/// action), so nothing is bootstrapped across it. Truncated episodes are
/// treated as ended too, like CleanRL's `ppo.py`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[f32],
    last_values: &[f32],
    b: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    assert!(
        b > 0 && n.is_multiple_of(b),
        "rollout of {n} entries is not [T][{b}]"
    );
    assert_eq!(values.len(), n);
    assert_eq!(dones.len(), n);
    assert_eq!(last_values.len(), b);
    let t_len = n / b;
    let mut adv = vec![0f32; n];
    for (e, &last) in last_values.iter().enumerate() {
        let mut running = 0f32;
        for t in (0..t_len).rev() {
            let i = t * b + e;
            let not_done = 1.0 - dones[i];
            let next_value = if t + 1 == t_len { last } else { values[i + b] };
            let delta = rewards[i] + gamma * next_value * not_done - values[i];
            running = delta + gamma * lambda * not_done * running;
            adv[i] = running;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_values() {
        // One env, three steps, the episode ends at t = 1.
        // γ = 0.5, λ = 0.5.
        // t=2: δ = 1 + 0.5·4·1 - 2 = 1;             A = 1
        // t=1: δ = 0 + 0 (done) - 1 = -1;          A = -1
        // t=0: δ = 2 + 0.5·1 - 3 = -0.5;           A = -0.5 + 0.25·(-1) = -0.75
        let (adv, ret) = gae(
            &[2.0, 0.0, 1.0],
            &[3.0, 1.0, 2.0],
            &[0.0, 1.0, 0.0],
            &[4.0],
            1,
            0.5,
            0.5,
        );
        let want = [-0.75, -1.0, 1.0];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        assert!((ret[0] - 2.25).abs() < 1e-6 && (ret[2] - 3.0).abs() < 1e-6);
    }

    #[test]
    fn envs_are_independent_and_lambda_one_gives_discounted_returns() {
        // Two envs interleaved [T][B]; env 1 is env 0 with rewards doubled.
        let r = [1.0, 2.0, 1.0, 2.0, 1.0, 2.0];
        let v = [0.0; 6];
        let d = [0.0; 6];
        let (adv, ret) = gae(&r, &v, &d, &[0.0, 0.0], 2, 0.9, 1.0);
        // λ = 1, V = 0: A_t = Σ γ^k r_{t+k}.
        let g0 = 1.0 + 0.9 + 0.81;
        assert!((adv[0] - g0).abs() < 1e-5);
        assert!((adv[1] - 2.0 * g0).abs() < 1e-5);
        assert_eq!(adv, ret);
    }
}
