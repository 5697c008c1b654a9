//! One step-level round trip through iceoryx2's own zenoh link (`iox2 link tunnel zenoh`,
//! iceoryx2 0.10, a prototype), the path a central learner would take to step simulator
//! workers on another host. Two iceoryx2 domains (file prefixes) on this machine stand in for
//! two hosts; a tunnel process per domain bridges them over zenoh (benches/link_round_trip.sh
//! starts everything). `pong PREFIX` answers every ping; `ping PREFIX N` sends N messages of
//! an ant batch's size (16 envs x 29 floats) one at a time, each after the answer to the one
//! before, and prints the round trips' p50 and p99. `ping` alone in one domain (with `pong` in
//! the same) gives the local shared-memory round trip for comparison. `config PREFIX` prints
//! the domain's iceoryx2 config file.
//!
//! The services allow two publishers and two subscribers: the tunnel opens its own pair on
//! each bridged service (qphil's runtime services allow one of each, so they could not be
//! bridged as they are).

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

/// An ant batch's observations: 16 envs x 29 f32, with the sequence number in word 0.
type Step = [u32; 464];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let (role, prefix) = match (args.first(), args.get(1)) {
        (Some(r), Some(p)) => (r.as_str(), p.as_str()),
        _ => {
            eprintln!("usage: link_round_trip ping|pong|config PREFIX [N]");
            std::process::exit(2)
        }
    };
    let n: usize = args.get(2).map(|s| s.parse().expect("N")).unwrap_or(1000);
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).expect("prefix");
    if role == "config" {
        // The whole config file of the domain, for the tunnel CLI (`./config/iceoryx2.toml`).
        print!("{}", toml::to_string(&config).expect("config as TOML"));
        return;
    }
    let node = NodeBuilder::new().config(&config).create::<ipc::Service>().expect("node");
    let service = |name: &str| {
        node.service_builder(&name.try_into().expect("service name"))
            .publish_subscribe::<Step>()
            .max_publishers(2)
            .max_subscribers(2)
            .open_or_create()
            .expect("service")
    };
    let (ping, pong) = (service("qphil/link/ping"), service("qphil/link/pong"));
    match role {
        "pong" => {
            let inbox = ping.subscriber_builder().create().expect("subscriber");
            let outbox = pong.publisher_builder().create().expect("publisher");
            loop {
                while let Some(sample) = inbox.receive().expect("receive") {
                    outbox.send_copy(*sample.payload()).expect("send");
                }
                std::thread::sleep(Duration::from_micros(20));
            }
        }
        "ping" => {
            let outbox = ping.publisher_builder().create().expect("publisher");
            let inbox = pong.subscriber_builder().create().expect("subscriber");
            let mut step: Step = [0; 464];
            // Until the first answer (the tunnels discover the services on their poll), ping
            // every 100 ms.
            let t0 = Instant::now();
            'warm: loop {
                outbox.send_copy(step).expect("send");
                let sent = Instant::now();
                while sent.elapsed() < Duration::from_millis(100) {
                    if inbox.receive().expect("receive").is_some() {
                        break 'warm;
                    }
                    std::thread::sleep(Duration::from_micros(20));
                }
                assert!(t0.elapsed() < Duration::from_secs(30), "no answer through the link within 30 s");
            }
            eprintln!("first answer after {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);
            std::thread::sleep(Duration::from_millis(200));
            while inbox.receive().expect("receive").is_some() {}
            let mut rtts = Vec::with_capacity(n);
            for i in 1..=n as u32 {
                step[0] = i;
                let sent = Instant::now();
                outbox.send_copy(step).expect("send");
                'answer: loop {
                    while let Some(sample) = inbox.receive().expect("receive") {
                        if sample.payload()[0] == i {
                            break 'answer;
                        }
                    }
                    assert!(sent.elapsed() < Duration::from_secs(10), "message {i} got no answer within 10 s");
                    std::hint::spin_loop();
                }
                rtts.push(sent.elapsed().as_secs_f64() * 1e6);
            }
            rtts.sort_by(f64::total_cmp);
            let q = |p: f64| rtts[((rtts.len() - 1) as f64 * p).round() as usize];
            println!(
                "{n} round trips of {} bytes: p50 {:.0} us, p99 {:.0} us",
                std::mem::size_of::<Step>(),
                q(0.5),
                q(0.99)
            );
        }
        other => panic!("role `{other}`: expected ping or pong"),
    }
}
