use camal::database::Database;
use camal::sequence::{Observation, SequenceMatcher, SequenceParams, SequenceResult};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let r = Database::load(std::path::Path::new(&a[1])).unwrap();
    let q = Database::load(std::path::Path::new(&a[2])).unwrap();
    let params: SequenceParams = serde_json::from_str(a.get(3).map(String::as_str).unwrap_or("{}")).unwrap();
    let mut queries = Vec::new();
    for i in 0..q.len() {
        queries.extend(q.descriptor_f32(i));
    }
    let mut scores = Vec::new();
    camal::matcher::score_many(&r, &queries, &mut scores);
    let n = r.len();
    // z of the true match vs best wrong
    let (mut zt, mut single) = (Vec::new(), 0);
    for i in 0..q.len() {
        let row = &scores[i * n..(i + 1) * n];
        let m = row.iter().sum::<f32>() / n as f32;
        let sd = (row.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / n as f32).sqrt();
        let t = (i.saturating_sub(2)..(i + 3).min(n)).map(|j| row[j]).fold(f32::MIN, f32::max);
        zt.push((t - m) / sd);
        let best = (0..n).max_by(|&x, &y| row[x].total_cmp(&row[y])).unwrap();
        if best.abs_diff(i) <= 2 {
            single += 1;
        }
    }
    zt.sort_by(f32::total_cmp);
    let mut m = SequenceMatcher::new(&params, n, 10);
    let mut out: Vec<SequenceResult> = Vec::new();
    for i in 0..q.len() {
        m.push(Observation::Row(&scores[i * n..(i + 1) * n]), &mut out);
    }
    m.finish(&mut out);
    let ok = out.iter().enumerate().filter(|(i, a)| a.reference.abs_diff(*i) <= 2).count();
    println!(
        "single R@1 {:.3}  sequence R@1 {:.3}  true-match z: p10 {:.2} p50 {:.2} p90 {:.2}",
        single as f64 / q.len() as f64,
        ok as f64 / out.len() as f64,
        zt[zt.len() / 10],
        zt[zt.len() / 2],
        zt[zt.len() * 9 / 10]
    );
}
