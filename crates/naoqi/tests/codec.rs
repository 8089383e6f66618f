//! The decoder never panics on any input, and what is encoded decodes back.

use mdqn_naoqi::message::{Kind, Message, HEADER, MAGIC};
use mdqn_naoqi::value::{decode, to_bytes};
use mdqn_naoqi::{Type, Value};
use proptest::prelude::*;

const SIGNATURES: &[&str] = &[
    "i",
    "I",
    "l",
    "L",
    "b",
    "f",
    "d",
    "s",
    "r",
    "m",
    "[m]",
    "{sm}",
    "(sI)",
    "[s]",
    "{I(Iss)<MetaSignal,uid,name,signature>}",
    mdqn_naoqi::session::META_OBJECT_SIGNATURE,
    "(sIsI[s]ss)<ServiceInfo,name,serviceId,machineId,processId,endpoints,sessionId,objectUid>",
    "+[d]",
    "[[[[m]]]]",
    "(v)",
    "[()]",
];

fn value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        any::<bool>().prop_map(Value::Bool),
        any::<i8>().prop_map(Value::Int8),
        any::<u16>().prop_map(Value::UInt16),
        any::<i32>().prop_map(Value::Int32),
        any::<u32>().prop_map(Value::UInt32),
        any::<i64>().prop_map(Value::Int64),
        any::<u64>().prop_map(Value::UInt64),
        any::<f64>()
            .prop_filter("NaN is not equal to itself", |v| !v.is_nan())
            .prop_map(Value::Double),
        proptest::collection::vec(any::<u8>(), 0..40).prop_map(Value::Str),
        proptest::collection::vec(any::<u8>(), 0..40).prop_map(Value::Raw),
    ];
    leaf.prop_recursive(4, 48, 6, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6).prop_map(Value::Tuple),
            proptest::collection::vec((inner.clone(), inner.clone()), 0..4).prop_map(Value::Map),
            proptest::collection::vec(inner.clone(), 0..6).prop_map(Value::List),
            proptest::option::of(inner).prop_map(|v| Value::Optional(v.map(Box::new))),
        ]
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]

    #[test]
    fn random_payloads_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300), k in 0..SIGNATURES.len()) {
        let t = Type::parse(SIGNATURES[k]).unwrap();
        let _ = decode(&t, &bytes);
    }

    #[test]
    fn random_messages_never_panic(mut bytes in proptest::collection::vec(any::<u8>(), 0..200), magic in any::<bool>()) {
        if magic && bytes.len() >= 4 {
            bytes[..4].copy_from_slice(&MAGIC.to_be_bytes());
        }
        let _ = Message::parse(&bytes);
        let _ = Message::read_from(&mut &bytes[..]);
    }

    #[test]
    fn random_signatures_never_panic(s in "[vbcCwWiIlLfdsrmoX\\[\\]{}()<>,+#a-z]{0,30}") {
        if let Ok(t) = Type::parse(&s) {
            // What parses prints back to a signature that parses the same.
            prop_assert_eq!(Type::parse(&t.to_string()).unwrap(), t);
        }
    }

    #[test]
    fn values_round_trip_as_dynamic(v in value()) {
        let bytes = to_bytes(&Type::Dynamic, &v).unwrap();
        let back = decode(&Type::Dynamic, &bytes).unwrap();
        // A dynamic value comes back with its natural type.
        prop_assert_eq!(back, v);
    }

    #[test]
    fn mutated_valid_payloads_never_panic(v in value(), flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8)) {
        let mut bytes = to_bytes(&Type::Dynamic, &v).unwrap();
        for (i, b) in flips {
            if !bytes.is_empty() {
                let n = bytes.len();
                bytes[i % n] ^= b;
            }
        }
        let _ = decode(&Type::Dynamic, &bytes);
    }
}

#[test]
fn the_header_is_laid_out_as_the_protocol_says() {
    let m = Message::new(7, Kind::Call, 2, 1, 100, vec![1, 2, 3]);
    let b = m.to_bytes();
    assert_eq!(b.len(), HEADER + 3);
    assert_eq!(&b[..4], &[0x42, 0xde, 0xad, 0x42]);
    assert_eq!(&b[4..8], &7u32.to_le_bytes());
    assert_eq!(&b[8..12], &3u32.to_le_bytes());
    assert_eq!(&b[12..16], &[0, 0, 1, 0]);
    assert_eq!(&b[16..28], &[2, 0, 0, 0, 1, 0, 0, 0, 100, 0, 0, 0]);
    assert_eq!(Message::parse(&b).unwrap(), (m, b.len()));
}

#[test]
fn bad_input_gives_errors_that_say_what_is_wrong() {
    let mut b = Message::new(1, Kind::Reply, 1, 1, 2, vec![]).to_bytes();
    b[0] = 0;
    assert!(Message::parse(&b)
        .unwrap_err()
        .to_string()
        .contains("bad magic"));
    b[0] = 0x42;
    b[14] = 99;
    assert!(Message::parse(&b)
        .unwrap_err()
        .to_string()
        .contains("unknown message type 99"));
    b[14] = 2;
    b[8..12].copy_from_slice(&(1u32 << 30).to_le_bytes());
    assert!(Message::parse(&b)
        .unwrap_err()
        .to_string()
        .contains("payload"));
    // A list announcing more elements than there are bytes.
    let t = Type::parse("[i]").unwrap();
    let e = decode(&t, &[255, 255, 255, 255]).unwrap_err().to_string();
    assert!(e.contains("elements announced"), "{e}");
    assert!(Type::parse("[i").is_err() && Type::parse("(i").is_err() && Type::parse("q").is_err());
    // Deep nesting is refused rather than recursed into.
    let deep = "[".repeat(200) + "i" + &"]".repeat(200);
    assert!(Type::parse(&deep)
        .unwrap_err()
        .to_string()
        .contains("deeply"));
}

#[test]
fn the_wire_forms_libqi_sent() {
    // Bytes as libqi 3.1.5 sent them (captured on loopback): an error reply
    // and a getImageRemote-like dynamic list.
    let err = b"\x01\x00\x00\x00s\x05\x00\x00\x00oops!";
    assert_eq!(decode(&Type::Dynamic, err).unwrap(), Value::from("oops!"));
    let mut img = b"\x03\x00\x00\x00[m]\x02\x00\x00\x00".to_vec();
    img.extend_from_slice(b"\x01\x00\x00\x00l\x40\x01\x00\x00\x00\x00\x00\x00");
    img.extend_from_slice(b"\x01\x00\x00\x00s\x02\x00\x00\x00\x01\x02");
    assert_eq!(
        decode(&Type::Dynamic, &img).unwrap(),
        Value::List(vec![Value::Int64(320), Value::Str(vec![1, 2])])
    );
}
