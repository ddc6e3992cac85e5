//! The text report, laid out like the paper's Table II so that each figure can be read
//! against the paper's row; `--json` carries everything, min and max included.

use super::Bench;

/// The report, laid out like the paper's Table II.
pub(crate) fn table(b: &Bench) -> String {
    let mut s = format!(
        "camal bench on {} ({} cores; camal's kernels: {}); SGEMM peak {:.0} GFLOP/s ({:.0} on one thread); memory read {:.1} GB/s\n\n",
        b.cpu, b.cores, b.kernels, b.sgemm_gflops, b.sgemm_gflops_one_thread, b.memory_read_gb_s
    );
    s += &format!(
        "{:<58} {:>8} {:>8} {:>8} {:>8} {:>10} {:>10} {:>8} {:>10}\n",
        "Method", "M_f ms", "M_e ms", "M_v ms", "t_e ms", "M_m ms", "M_q ms", "mAh", "desc. KB"
    );
    s += &format!(
        "{:<58} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>10.5} {:>10.2} {:>8.2} {:>10.0}\n",
        "CAMAL, paper (Xeon Gold 6134, 32 cores; float64)", 13.85, 110.0, 2.68, 126.53, 0.07, 240.07, 3.48, 393.0
    );
    for m in &b.models {
        let mq = m.m_q.iter().find(|(r, _)| *r == 1622).map(|p| p.1).unwrap_or(0.0);
        s += &format!(
            "{:<58} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>10.5} {:>10.2} {:>8.3} {:>10.0}\n",
            m.name,
            m.m_f.median,
            m.m_e.median,
            m.m_v.median,
            m.t_e.median,
            m.m_m_single.median,
            mq,
            m.battery_mah,
            m.descriptor_bytes as f64 / 1000.0
        );
    }
    s += "\nmedians; min..max in --json. M_m: one query against R = 1622; M_q = t_e + M_m * R at R = 1622;\n";
    s += "mAh = (U_e * t_e + U_m * t_m) * Q / (2.5 * 3600), t in ms, Q = 1622, U measured CPU utilisation.\n\n";
    for m in &b.models {
        s += &format!("{}:\n", m.name);
        s += &format!(
            "  CNN {:.3} GFLOP at {}: {:.1} GFLOP/s = {:.0}% of SGEMM peak; M_f {:.2} ms ({:.2}..{:.2}), of which the forward pass {:.2} ms ({:.2}..{:.2}; the rest: resize, normalisation, copying out)\n",
            m.cnn_gflop,
            m.input,
            m.cnn_gflops,
            100.0 * m.cnn_share_of_peak,
            m.m_f.median,
            m.m_f.min,
            m.m_f.max,
            m.forward.median,
            m.forward.min,
            m.forward.max
        );
        if let Some([a, b]) = m.core_round_trip_ns {
            s += &format!(
                "  a cache line's round trip between two cores: {a:.0} ns before the CNN was timed, {b:.0} ns after (about 75 where they share a cache)\n"
            );
        }
        s += &format!(
            "  regions: {:.0} per layer before selection, N = {}; M_e {:.3} ms ({:.3}..{:.3}); M_v {:.3} ms ({:.3}..{:.3})\n",
            m.regions_per_layer, m.n, m.m_e.median, m.m_e.min, m.m_e.max, m.m_v.median, m.m_v.min, m.m_v.max
        );
        s += &format!(
            "  matching: single query {:.5} ms/pair ({:.0}% of memory bandwidth at {} B/reference; i8 storage {:.5} ms/pair, {:.0}%), batched {:.6} ms/pair ({:.0} GFLOP/s = {:.0}% of peak)\n",
            m.m_m_single.median,
            100.0 * m.single_share_of_bandwidth,
            m.database_bytes_per_reference,
            m.m_m_single_i8.median,
            100.0 * m.single_i8_share_of_bandwidth,
            m.m_m_batched.median,
            m.batched_gflops,
            100.0 * m.batched_share_of_peak
        );
        let mq: Vec<String> = m.m_q.iter().map(|(r, t)| format!("R={r}: {t:.1}")).collect();
        s += &format!("  M_q ms: {}\n", mq.join(", "));
    }
    if let Some(m) = b.models.first() {
        s += &format!(
            "\nlatency (one frame, all {} cores): t_e {:.2} ms ({:.2}..{:.2}), CNN {:.2} ms\n",
            b.cores, m.t_e.median, m.t_e.min, m.t_e.max, m.m_f.median
        );
    }
    let f = &b.frame_costs;
    s += &format!(
        "\nframes of the log ({}): decoding {:.2} ms a frame ({} reduced to {} for the CNN; a full-size decode {:.2} ms), resizing into the CNN's input {:.2} ms (from full size {:.2} ms)\n",
        b.stream.first().map_or("", |st| st.log.as_str()),
        f.decode_ms.median,
        f.source,
        f.decoded,
        f.full_decode_ms.median,
        f.resize_ms.median,
        f.full_resize_ms.median
    );
    for st in &b.stream {
        let cnn = format!("{}x{} thread(s)", st.workers["cnn"], st.cnn_threads);
        s += &format!(
            "\nthroughput, cnn_mode = \"{}\" (CNN workers {cnn}): streaming {} frames of {}: {:.1} frames/s; bound by the slowest stage {:.1}/s ({:.0}%); no overlap would give {:.1}/s\n",
            format!("{:?}", st.mode).to_lowercase(),
            st.frames,
            st.log,
            st.frames_per_second,
            st.bound_frames_per_second,
            100.0 * st.share_of_bound,
            st.serial_frames_per_second
        );
        let stages: Vec<String> =
            st.stage_ms.iter().map(|(k, v)| format!("{k} {v:.2} ms x{}", st.workers[k])).collect();
        s += &format!("  stages: {}; {:.2} of {} cores busy\n", stages.join(", "), st.cores_busy, b.cores);
    }
    if let Some(v) = &b.versus_sample {
        let list = |x: &[f64]| x.iter().map(|f| format!("{f:.1}")).collect::<Vec<_>>().join(", ");
        s += &format!(
            "\nthe log against the sample drive ({}), streamed in turns: {:.2} of its frames/s (median of {} turns; log {} frames/s, sample {}); CPU per frame: log {} ms, sample {} ms, so {:.2} of its frames/s where the cores are the stream's alone\n",
            v.sample,
            v.ratio,
            v.log_frames_per_second.len(),
            list(&v.log_frames_per_second),
            list(&v.sample_frames_per_second),
            list(&v.log_cpu_ms_per_frame),
            list(&v.sample_cpu_ms_per_frame),
            v.cpu_ratio
        );
    }
    for q in &b.sequence {
        s += &format!(
            "\nsequence stage (lag {}) at R = {}: M_s {:.3} ms/query ({:.3}..{:.3}) = {:.1}% of M_m x R, {:.1}% of M_q",
            q.lag,
            q.references,
            q.m_s.median,
            q.m_s.min,
            q.m_s.max,
            100.0 * q.share_of_matching,
            100.0 * q.share_of_retrieval
        );
    }
    s += &format!("\n\npeak resident memory {:.0} MiB\n", b.peak_rss_mib);
    s
}
