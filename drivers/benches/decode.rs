//! Decoder throughput: standard samples and express capsules through `rplidar::Decoder`, in bytes
//! and in samples per second (the A1 produces at most 8,000 samples/s).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use sonic_drivers::rplidar::Decoder;
use sonic_drivers::rplidar::protocol::{Cabin, Capsule, Descriptor, SAMPLES_PER_CAPSULE, Sample};
use std::hint::black_box;

const SAMPLES: usize = 20_000;
const CAPSULES: usize = 1_000;

fn standard_stream() -> Vec<u8> {
    let mut v = Descriptor::STANDARD_SCAN.encode().to_vec();
    for i in 0..SAMPLES {
        let s = Sample {
            start: i % 400 == 0,
            quality: 47,
            angle_q6: ((i % 400) * 23040 / 400) as u16,
            distance_q2: (4000 + i % 3000) as u16,
        };
        v.extend_from_slice(&s.encode());
    }
    v
}

fn express_stream() -> Vec<u8> {
    let mut v = Descriptor::EXPRESS_SCAN.encode().to_vec();
    for k in 0..CAPSULES {
        let mut cabins = [Cabin::default(); 16];
        for (j, c) in cabins.iter_mut().enumerate() {
            c.distance_mm = [1000 + j as u16, 2000 + j as u16];
            c.offset_q3 = [(j % 8) as u8, 0];
        }
        let c = Capsule {
            start: k == 0,
            start_angle_q6: ((k * 32 % 400) * 23040 / 400) as u16,
            cabins,
        };
        v.extend_from_slice(&c.encode());
    }
    v
}

fn decode(data: &[u8]) -> u64 {
    let mut d = Decoder::new();
    let mut n = 0u64;
    // Feed in 256-byte reads, as the driver does from the port.
    for chunk in data.chunks(256) {
        d.feed(chunk, |e| {
            black_box(&e);
            n += 1;
        });
    }
    n
}

fn bench(c: &mut Criterion) {
    let std_data = standard_stream();
    let exp_data = express_stream();
    let mut g = c.benchmark_group("decode_bytes");
    g.throughput(Throughput::Bytes(std_data.len() as u64));
    g.bench_function("standard", |b| b.iter(|| decode(black_box(&std_data))));
    g.throughput(Throughput::Bytes(exp_data.len() as u64));
    g.bench_function("express", |b| b.iter(|| decode(black_box(&exp_data))));
    g.finish();
    let mut g = c.benchmark_group("decode_samples");
    g.throughput(Throughput::Elements(SAMPLES as u64));
    g.bench_function("standard", |b| b.iter(|| decode(black_box(&std_data))));
    g.throughput(Throughput::Elements(
        ((CAPSULES - 1) * SAMPLES_PER_CAPSULE) as u64,
    ));
    g.bench_function("express", |b| b.iter(|| decode(black_box(&exp_data))));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
