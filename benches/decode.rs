//! The cost of decoding a query JPEG with the scan check (`imagery::decode`: the walk of
//! the Huffman data that finds a truncated scan, then the decode) against the `image`
//! crate's decode alone, on a noisy 12 Mpx JPEG (the worst case: the most entropy-coded
//! data) and a real DJI photo. `cargo bench --bench decode`; report the ratio and the CPU.

use std::time::Instant;
fn main() {
    let w = 4000u32;
    let h = 3000u32;
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let v = ((x / 3).wrapping_mul(2_654_435_761) ^ (y / 3).wrapping_mul(40_503)) >> 9;
        image::Rgb([v as u8, (v >> 8) as u8, ((x + y) / 7) as u8])
    });
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Jpeg).unwrap();
    let jpeg = buf.into_inner();
    let photo = std::fs::read("../shared/data/brighton_beach/drone/DJI_0018.JPG").unwrap();
    for (name, b) in [("synthetic 12 Mpx", &jpeg), ("DJI_0018 0.56 Mpx", &photo)] {
        let n = 5;
        let t = Instant::now();
        for _ in 0..n {
            image::load_from_memory(b).unwrap();
        }
        let lenient = t.elapsed().as_secs_f64() / n as f64;
        let t = Instant::now();
        for _ in 0..n {
            skyfix::imagery::decode(b).unwrap();
        }
        let ours = t.elapsed().as_secs_f64() / n as f64;
        println!("{name} ({} bytes): image crate {:.1} ms, skyfix decode (scan + decode) {:.1} ms, ratio {:.2}", b.len(), lenient * 1e3, ours * 1e3, ours / lenient);
    }
}
