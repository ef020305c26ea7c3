//! The byte encodings `docs/PLANT-PROTOCOL.md` quotes, pinned: each worked example of a
//! per-round message is encoded with [`protocol::encode_round`] and compared with the hex
//! string the document prints, then those bytes are decoded back with the public decode
//! functions. The example run spec is pinned the same way (JSON, [`protocol::encode`]).
//! A change to a wire type, to the protocol version or to the serialiser fails here, and
//! the document must change with it.

use marl_core::{
    ActorKind, CriticPreset, MixRule, RewardSign, RunConfig, StepRule, TopologySpec, WeightRule,
};
use protocol::{
    ActionMsg, Deadlines, GossipMsg, PROTOCOL_VERSION, PlantMsg, Reject, RewardMsg, RunSpec,
    Timing, Window, decode_action, decode_gossip, decode_plant, decode_reward, decode_spec, encode,
    encode_round,
};

/// Lower-case hex, two digits per byte, no separators.
fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The bytes of a hex string as the document prints it (spaces allowed between bytes).
fn unhex(text: &str) -> Vec<u8> {
    let digits: Vec<u8> = text.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
    assert_eq!(digits.len() % 2, 0, "whole bytes: {text}");
    digits
        .chunks(2)
        .map(|pair| u8::from_str_radix(std::str::from_utf8(pair).unwrap(), 16).unwrap())
        .collect()
}

/// The document's examples are of protocol version 5.
#[test]
fn the_examples_are_of_protocol_version_5() {
    assert_eq!(PROTOCOL_VERSION, 5);
}

// Worked examples, as docs/PLANT-PROTOCOL.md section 3 prints them (grouped by field).
const PROMPT_HEX: &str = "00 05 ac02 9a9999999999b93f";
const STEP_HEX: &str = "01 05 ac02 9a9999999999b93f \
                        02 0000000000000000 000000000000d8bf \
                        02 0000000000000000 000000000000d0bf \
                        000000000000f83f 01 00";
const REWARD_HEX: &str = "05 ac02 01 00000000000006c0";
const ACTION_HEX: &str = "05 ad02 01 000000000000e43f 000000000000e03f 01 01";
const GOSSIP_HEX: &str = "05 ad02 01 01 05 000000000000f03f 000000000000e0bf \
                          0000000000000000 0000000000000040 9a9999999999b93f";

fn prompt() -> PlantMsg {
    PlantMsg::Prompt {
        v: PROTOCOL_VERSION,
        round: 300,
        s: 0.1,
    }
}

fn step() -> PlantMsg {
    PlantMsg::Step {
        v: PROTOCOL_VERSION,
        round: 300,
        s: 0.1,
        actions: vec![0.0, -0.375],
        means: vec![0.0, -0.25],
        s_next: 1.5,
        missing: vec![0],
    }
}

fn reward() -> RewardMsg {
    RewardMsg {
        v: PROTOCOL_VERSION,
        round: 300,
        agent: 1,
        reward: -2.75,
    }
}

fn action() -> ActionMsg {
    ActionMsg {
        v: PROTOCOL_VERSION,
        round: 301,
        agent: 1,
        a: 0.625,
        eta: 0.5,
        degree: 1,
        heard: 1,
    }
}

fn gossip() -> GossipMsg {
    GossipMsg {
        v: PROTOCOL_VERSION,
        round: 301,
        from: 1,
        degree: 1,
        w: vec![1.0, -0.5, 0.0, 2.0, 0.1],
    }
}

/// Accepts exactly round `now`.
fn only(now: u64) -> Window {
    Window {
        now,
        behind: 0,
        ahead: 0,
    }
}

#[test]
fn prompt_bytes() {
    let bytes = encode_round(&prompt());
    assert_eq!(hex(&bytes), hex(&unhex(PROMPT_HEX)));
    assert_eq!(bytes.len(), 12);
    assert_eq!(decode_plant(&unhex(PROMPT_HEX), 2), Ok(prompt()));
}

#[test]
fn step_bytes_with_two_agents() {
    let bytes = encode_round(&step());
    assert_eq!(hex(&bytes), hex(&unhex(STEP_HEX)));
    assert_eq!(bytes.len(), 56);
    assert_eq!(decode_plant(&unhex(STEP_HEX), 2), Ok(step()));
    // The same bytes in a run of three agents: two actions and means where three belong.
    assert_eq!(decode_plant(&unhex(STEP_HEX), 3), Err(Reject::Dimension));
}

#[test]
fn reward_bytes() {
    let bytes = encode_round(&reward());
    assert_eq!(hex(&bytes), hex(&unhex(REWARD_HEX)));
    assert_eq!(bytes.len(), 12);
    // Received on `reward/1` by agent 1.
    assert_eq!(decode_reward(&unhex(REWARD_HEX), 1, 1), Ok(reward()));
    // On another agent's key, or heard by another agent: not addressed to it.
    assert_eq!(
        decode_reward(&unhex(REWARD_HEX), 0, 0),
        Err(Reject::Addressee)
    );
    assert_eq!(
        decode_reward(&unhex(REWARD_HEX), 1, 0),
        Err(Reject::Addressee)
    );
}

#[test]
fn action_bytes() {
    let bytes = encode_round(&action());
    assert_eq!(hex(&bytes), hex(&unhex(ACTION_HEX)));
    assert_eq!(bytes.len(), 22);
    // Received on `action/1` in a run of two agents, while round 301 is collected.
    assert_eq!(
        decode_action(&unhex(ACTION_HEX), 1, 2, only(301)),
        Ok(action())
    );
    assert_eq!(
        decode_action(&unhex(ACTION_HEX), 0, 2, only(301)),
        Err(Reject::Sender)
    );
    assert_eq!(
        decode_action(&unhex(ACTION_HEX), 1, 2, only(302)),
        Err(Reject::Stale)
    );
    assert_eq!(
        decode_action(&unhex(ACTION_HEX), 1, 2, only(300)),
        Err(Reject::Future)
    );
}

#[test]
fn gossip_bytes() {
    let bytes = encode_round(&gossip());
    assert_eq!(hex(&bytes), hex(&unhex(GOSSIP_HEX)));
    assert_eq!(bytes.len(), 46);
    // Received by agent 0 on `gossip/1/0`, in a run of two agents with K = 5.
    assert_eq!(
        decode_gossip(&unhex(GOSSIP_HEX), 1, 0, 0, 2, 5, only(301)),
        Ok(gossip())
    );
}

/// What section 3 says every per-round decoder does before it looks at a field.
#[test]
fn the_payload_is_exactly_one_message_of_this_version() {
    let mut long = unhex(PROMPT_HEX);
    long.push(0);
    assert_eq!(decode_plant(&long, 2), Err(Reject::Malformed));
    let short = unhex(PROMPT_HEX);
    assert_eq!(
        decode_plant(&short[..short.len() - 1], 2),
        Err(Reject::Malformed)
    );
    // A variant index after Step names no message.
    let mut unknown = unhex(PROMPT_HEX);
    unknown[0] = 2;
    assert_eq!(decode_plant(&unknown, 2), Err(Reject::Malformed));
    // Version 4 (the previous one): the second byte.
    let mut old = unhex(PROMPT_HEX);
    old[1] = 4;
    assert_eq!(decode_plant(&old, 2), Err(Reject::Version));
    // A NaN state (f64 bits 0x7ff8000000000000).
    let nan = unhex("00 05 ac02 000000000000f87f");
    assert_eq!(decode_plant(&nan, 2), Err(Reject::NonFinite));
    // The size cap of the plant key: 64 + 26 N bytes (116 for N = 2).
    assert_eq!(decode_plant(&[0u8; 117], 2), Err(Reject::TooLarge));
    // A varint is read as such wherever it is, minimal or not: round 300 written in three
    // bytes instead of two still decodes (a plant should write the minimal form).
    let padded = unhex("00 05 ac8200 9a9999999999b93f");
    assert_eq!(decode_plant(&padded, 2), Ok(prompt()));
}

/// The run spec of section 4's example, as `netmarl plant --run demo --n 3` serves it.
const SPEC_JSON: &str = r#"{"v":5,"run":"demo","agents":{"n":3,"state_dim":1,"action_dim":1,"seed":1,"sigma":0.1,"critic":"compat","actor":"epg","weights":"uniform","mixing":"weighted","topology":"random","t0":1000.0,"critic_exponent":0.65,"actor_exponent":0.85,"theta_max":10.0,"step_rule":"scaled"},"timing":{"gossip_deadline_ms":400,"action_deadline_ms":1000,"period_ms":0,"start_timeout_ms":30000,"deadlines":"adaptive"},"checkpoint_every":100,"plant":{"model":"paper","phi":0.9,"reward":"cost"}}"#;

fn demo_spec() -> RunSpec {
    RunSpec {
        v: PROTOCOL_VERSION,
        run: "demo".into(),
        config: RunConfig {
            seed: 1,
            n: 3,
            phi: 0.9,
            sigma: 0.1,
            reward: RewardSign::Cost,
            critic: CriticPreset::Compat,
            actor: ActorKind::Epg,
            weights: WeightRule::Uniform,
            mixing: MixRule::Weighted,
            clip_norm: None,
            topology: TopologySpec::Random,
            t0: 1000.0,
            critic_exponent: 0.65,
            actor_exponent: 0.85,
            theta_max: 10.0,
            step_rule: StepRule::Scaled,
        },
        timing: Timing {
            gossip_deadline_ms: 400,
            action_deadline_ms: 1000,
            period_ms: 0,
            start_timeout_ms: 30_000,
            deadlines: Deadlines::Adaptive,
        },
        checkpoint_every: 100,
    }
}

#[test]
fn the_example_spec_is_what_the_plant_serves_and_what_agents_accept() {
    assert_eq!(String::from_utf8(encode(&demo_spec())).unwrap(), SPEC_JSON);
    assert_eq!(decode_spec(SPEC_JSON.as_bytes(), "demo"), Ok(demo_spec()));
    assert_eq!(
        decode_spec(SPEC_JSON.as_bytes(), "other").map_err(|e| e.reason),
        Err(Reject::Sender)
    );
}

/// Section 4's notes on the JSON forms: the optional fields and their defaults, the
/// edge-list topology, the trimmed mixing rule, the plant section (optional, any object,
/// only the `paper` model parsed), the scalar dimensions, and that unknown fields and
/// another version's shape are refused with the reason counted.
#[test]
fn spec_json_forms() {
    // Without the optional fields: `mixing` weighted, `clip_norm` none, `deadlines`
    // adaptive, and no `plant` (phi and reward at their defaults, unused by agents).
    let minimal = r#"{"v":5,"run":"demo","agents":{"n":3,"state_dim":1,"action_dim":1,"seed":1,"sigma":0.1,"critic":"compat","actor":"epg","weights":"uniform","topology":"random","t0":1000.0,"critic_exponent":0.65,"actor_exponent":0.85,"theta_max":10.0,"step_rule":"scaled"},"timing":{"gossip_deadline_ms":400,"action_deadline_ms":1000,"period_ms":0,"start_timeout_ms":30000},"checkpoint_every":100}"#;
    assert_eq!(decode_spec(minimal.as_bytes(), "demo"), Ok(demo_spec()));

    // A plant of your own describes itself as it likes; the agents take the same run.
    let own = minimal.replace(
        r#""checkpoint_every":100}"#,
        r#""checkpoint_every":100,"plant":{"model":"rig-7","gains":[1,2],"site":"hall b"}}"#,
    );
    assert_eq!(decode_spec(own.as_bytes(), "demo"), Ok(demo_spec()));
    // The paper model's section is parsed strictly into the simulator's phi and reward.
    let paper = SPEC_JSON.replace(
        r#""phi":0.9,"reward":"cost""#,
        r#""phi":0.5,"reward":"paper-literal""#,
    );
    let got = decode_spec(paper.as_bytes(), "demo").unwrap();
    assert_eq!(
        (got.config.phi, got.config.reward),
        (0.5, RewardSign::PaperLiteral)
    );
    for (bad, says) in [
        (SPEC_JSON.replace(r#""phi":0.9,"#, ""), "model \"paper\""),
        (
            SPEC_JSON.replace(r#""reward":"cost""#, r#""reward":"cost","k":1"#),
            "model \"paper\"",
        ),
        (SPEC_JSON.replace(r#""phi":0.9"#, r#""phi":1.5"#), "phi"),
        (
            SPEC_JSON.replace(
                r#""plant":{"model":"paper","phi":0.9,"reward":"cost"}"#,
                r#""plant":[1]"#,
            ),
            "expected an object, got an array",
        ),
        (
            SPEC_JSON.replace(r#""state_dim":1"#, r#""state_dim":2"#),
            "state_dim = 2",
        ),
        (
            SPEC_JSON.replace(r#""action_dim":1"#, r#""action_dim":3"#),
            "action_dim = 3",
        ),
    ] {
        let e = decode_spec(bad.as_bytes(), "demo").unwrap_err();
        assert_eq!(e.reason, Reject::Invalid, "{bad}: {e}");
        assert!(e.to_string().contains(says), "{e} does not say {says:?}");
    }

    let mut forms = demo_spec();
    forms.config.topology = TopologySpec::Edges(vec![(0, 1), (1, 2)]);
    forms.config.mixing = MixRule::Trimmed(1);
    forms.config.n = 4;
    forms.config.clip_norm = Some(5.0);
    let text = String::from_utf8(encode(&forms)).unwrap();
    assert!(
        text.contains(r#""topology":{"edges":[[0,1],[1,2]]}"#),
        "{text}"
    );
    assert!(text.contains(r#""mixing":{"trimmed":1}"#), "{text}");
    assert!(text.contains(r#""clip_norm":5.0"#), "{text}");
    assert_eq!(decode_spec(text.as_bytes(), "demo"), Ok(forms));

    // A field the agents' part or the spec does not have is refused.
    for extra in [
        SPEC_JSON.replace(
            r#""checkpoint_every":100"#,
            r#""checkpoint_every":100,"x":1"#,
        ),
        SPEC_JSON.replace(r#""n":3,"#, r#""n":3,"phi":0.9,"#),
    ] {
        assert_eq!(
            decode_spec(extra.as_bytes(), "demo").map_err(|e| e.reason),
            Err(Reject::Malformed),
            "{extra}"
        );
    }
    // A spec of version 4 (one `config` holding the plant's fields too) is another
    // version, and says so.
    let v4 = r#"{"v":4,"run":"demo","config":{"seed":1,"n":3,"phi":0.9},"timing":{},"checkpoint_every":100}"#;
    let e = decode_spec(v4.as_bytes(), "demo").unwrap_err();
    assert_eq!(e.reason, Reject::Version);
    assert!(
        e.to_string()
            .contains("protocol version 4 (this build speaks 5)"),
        "{e}"
    );
    // Without a step rule the spec is incomplete (version 4 defaulted it to the paper's).
    let no_rule = SPEC_JSON.replace(r#","step_rule":"scaled""#, "");
    assert_eq!(
        decode_spec(no_rule.as_bytes(), "demo").map_err(|e| e.reason),
        Err(Reject::Malformed)
    );
}
