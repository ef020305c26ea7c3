//! Property tests of the one decode path: arbitrary bytes, and well-formed messages with
//! arbitrary (often wrong) fields. A decoder never panics, and what it accepts always
//! satisfies the contract: right version, sender, addressee, dimensions, finite numbers,
//! a round inside the window. Case counts: `PROPTEST_CASES` (default 16,384 per property).

use proptest::prelude::*;
use protocol::{
    ActionMsg, AgentView, GossipMsg, PROTOCOL_VERSION, PlantMsg, Reject, RewardMsg, Window,
    decode_action, decode_control, decode_control_reply, decode_gossip, decode_plant,
    decode_plant_status, decode_reward, decode_spec, decode_state, decode_telemetry, encode,
    encode_round,
};

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|c| c.parse().ok())
        .unwrap_or(16_384)
}

/// Floats with every class represented: ordinary, huge, tiny, zero, NaN, infinities.
fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        40 => -1e3f64..1e3,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => any::<f64>(),
    ]
}

fn window() -> impl Strategy<Value = Window> {
    (0u64..1000, 0u64..3, 0u64..3).prop_map(|(now, behind, ahead)| Window { now, behind, ahead })
}

fn in_window(w: Window, round: u64) -> bool {
    round + w.behind >= w.now && round <= w.now + w.ahead
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases()))]

    #[test]
    fn arbitrary_bytes_never_panic_and_are_never_accepted_wrongly(
        bytes in proptest::collection::vec(any::<u8>(), 0..600),
        from in 0usize..6, to in 0usize..6, me in 0usize..6, w in window(),
    ) {
        let (n, k) = (5, 4);
        if let Ok(m) = decode_gossip(&bytes, from, to, me, n, k, w) {
            prop_assert_eq!(m.v, PROTOCOL_VERSION);
            prop_assert!(m.w.len() == k && m.w.iter().all(|x| x.is_finite()));
            prop_assert!(m.from == from && from < n && from != me && to == me);
            prop_assert!(in_window(w, m.round));
        }
        if let Ok(m) = decode_action(&bytes, from, n, w) {
            prop_assert!(m.agent == from && from < n && m.a.is_finite() && m.eta.is_finite());
            prop_assert!(m.degree < n && m.heard <= m.degree);
        }
        if let Ok(PlantMsg::Step { actions, means, s, s_next, missing, .. }) = decode_plant(&bytes, n) {
            prop_assert!(actions.len() == n && means.len() == n);
            prop_assert!(actions.iter().chain(&means).chain([&s, &s_next]).all(|x| x.is_finite()));
            prop_assert!(missing.iter().all(|&j| j < n));
        }
        if let Ok(m) = decode_reward(&bytes, from, me) {
            prop_assert!(m.agent == me && m.reward.is_finite());
        }
        // The JSON decoders on the same bytes: no panic whatever they return.
        let _ = decode_telemetry(&bytes, from, n);
        let _ = decode_plant_status(&bytes, n);
        let _ = decode_control(&bytes);
        if let Ok(m) = decode_control_reply(&bytes) {
            prop_assert_eq!(m.v, PROTOCOL_VERSION);
        }
        if let Ok(v) = decode_state(&bytes, from, n, k) {
            prop_assert!(v.id == from && from < n && v.w.len() == k);
        }
        if let Ok(spec) = decode_spec(&bytes, "r") {
            prop_assert!(spec.run == "r" && spec.config.validate().is_ok());
        }
    }

    #[test]
    fn well_formed_gossip_is_accepted_exactly_when_it_meets_the_contract(
        (me, key_from, key_to, from, v) in (0usize..6, 0usize..7).prop_flat_map(|(me, kf)| (
            Just(me), Just(kf),
            prop_oneof![4 => Just(me), 1 => 0usize..7],
            prop_oneof![4 => Just(kf), 1 => 0usize..7],
            prop_oneof![4 => Just(PROTOCOL_VERSION), 1 => any::<u32>()],
        )),
        (win, round) in window().prop_flat_map(|w| (
            Just(w),
            prop_oneof![4 => w.now.saturating_sub(w.behind)..=w.now + w.ahead, 1 => 0u64..1010],
        )),
        degree in prop_oneof![4 => 0usize..6, 1 => 0usize..100],
        w in prop_oneof![
            4 => proptest::collection::vec(any_f64(), 5),
            1 => proptest::collection::vec(any_f64(), 0..9),
        ],
    ) {
        let (n, k) = (6, 5);
        let bytes = encode_round(&GossipMsg { v, round, from, degree, w: w.clone() });
        let ok = v == PROTOCOL_VERSION
            && from == key_from && key_from < n && key_from != me
            && key_to == me
            && w.len() == k && degree < n
            && w.iter().all(|x| x.is_finite())
            && in_window(win, round);
        let got = decode_gossip(&bytes, key_from, key_to, me, n, k, win);
        prop_assert_eq!(got.is_ok(), ok, "{:?}", got);
        if let Ok(m) = got {
            // Accepted vectors arrive bit for bit.
            prop_assert!(m.w.iter().zip(&w).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn oversized_vectors_are_refused_before_decoding(extra in 1usize..5000) {
        let k = 5;
        let bytes = encode_round(&GossipMsg {
            v: PROTOCOL_VERSION, round: 3, from: 1, degree: 1, w: vec![0.5; k + 8 + extra],
        });
        let got = decode_gossip(&bytes, 1, 0, 0, 4, k, Window { now: 3, behind: 0, ahead: 0 });
        prop_assert!(got == Err(Reject::TooLarge) || got == Err(Reject::Dimension), "{:?}", got);
    }

    #[test]
    fn well_formed_plant_action_and_reward_messages_meet_the_contract(
        round in 0u64..20, n in 1usize..6, len_a in 0usize..7, len_m in 0usize..7,
        xs in proptest::collection::vec(any_f64(), 14),
        missing in proptest::collection::vec(0usize..8, 0..3),
        agent in 0usize..7, key in 0usize..7, degree in 0usize..7, heard in 0usize..7,
    ) {
        let step = PlantMsg::Step {
            v: PROTOCOL_VERSION, round, s: xs[0], actions: xs[1..1 + len_a].to_vec(),
            means: xs[7..7 + len_m].to_vec(), s_next: xs[13], missing: missing.clone(),
        };
        let ok = len_a == n && len_m == n && missing.iter().all(|&j| j < n)
            && xs[..1 + len_a].iter().chain(&xs[7..7 + len_m]).chain([&xs[13]]).all(|x| x.is_finite());
        prop_assert_eq!(decode_plant(&encode_round(&step), n).is_ok(), ok);
        let act = ActionMsg { v: PROTOCOL_VERSION, round, agent, a: xs[1], eta: xs[2], degree, heard };
        let w = Window { now: round, behind: 0, ahead: 0 };
        let ok = agent == key && key < n && xs[1].is_finite() && xs[2].is_finite()
            && degree < n && heard <= degree;
        prop_assert_eq!(decode_action(&encode_round(&act), key, n, w).is_ok(), ok);
        let rew = RewardMsg { v: PROTOCOL_VERSION, round, agent, reward: xs[3] };
        let me = agent % 3;
        let ok = agent == key && key == me && xs[3].is_finite();
        prop_assert_eq!(decode_reward(&encode_round(&rew), key, me).is_ok(), ok);
    }

}

proptest! {
    // A quarter of the cases: each is a JSON round trip of a whole state.
    #![proptest_config(ProptestConfig::with_cases(cases() / 4))]

    /// An agent's state with arbitrary (often wrong) fields: accepted exactly when it meets
    /// the contract.
    #[test]
    fn well_formed_states_are_accepted_exactly_when_they_meet_the_contract(
        (id, key) in (0usize..7, 0usize..7).prop_flat_map(|(id, key)| (
            Just(id), prop_oneof![4 => Just(id), 1 => Just(key)],
        )),
        degree in prop_oneof![4 => 0usize..6, 1 => 0usize..100],
        len_w in prop_oneof![4 => Just(5usize), 1 => 0usize..9],
        len_theta in prop_oneof![4 => Just(marl_core::env::POLICY_FEATURES), 1 => 0usize..9],
        xs in proptest::collection::vec(any_f64(), 4),
        ids in proptest::collection::vec(prop_oneof![8 => 0usize..6, 1 => 6usize..9], 0..8),
    ) {
        let (n, k) = (6, 5);
        let view = AgentView {
            id,
            degree,
            w: vec![xs[0]; len_w],
            theta: vec![xs[1]; len_theta],
            mu: xs[2],
            weights: ids.iter().map(|&j| (j, xs[3])).collect(),
            neighbours: ids.clone(),
            ..AgentView::default()
        };
        // JSON cannot carry a non-finite number: such a view does not even encode to a
        // number, and is refused as malformed.
        let nums = [xs[0], xs[1], xs[2], xs[3]];
        let used = [len_w > 0, len_theta > 0, true, !ids.is_empty()];
        let finite = nums.iter().zip(used).all(|(x, u)| !u || x.is_finite());
        let ok = id == key && key < n
            && len_w == k && len_theta == marl_core::env::POLICY_FEATURES
            && degree < n && ids.len() <= n && ids.iter().all(|&j| j < n)
            && finite;
        let got = decode_state(&encode(&view), key, n, k);
        prop_assert_eq!(got.is_ok(), ok, "{:?}", got);
        if let Ok(v) = got {
            prop_assert_eq!(v, view);
        }
    }
}
