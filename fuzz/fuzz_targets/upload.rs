//! The HTTP upload path of `/v1/locate`: the Content-Type (raw image types, multipart with its
//! boundary, anything else) and the multipart body parsed as the service parses it. The input's
//! first line is the Content-Type, the rest the body.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let (ct, body) = match data.iter().position(|&b| b == b'\n') {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    let mut headers = axum::http::HeaderMap::new();
    if let Ok(v) = axum::http::HeaderValue::from_bytes(ct) {
        headers.insert(axum::http::header::CONTENT_TYPE, v);
    }
    let _ = vpr_server::parse_upload(&headers, axum::body::Bytes::copy_from_slice(body), 1 << 20);
});
