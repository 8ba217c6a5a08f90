//! Pre-processing (resize, normalise, NCHW) and pooling of a model's output: tokens to one
//! L2-normalised vector, and the patch descriptors.

use super::*;

/// Resize + normalise + NCHW, see the module docs.
pub fn preprocess_into(m: &Manifest, img: &RgbImage, out: &mut [f32]) {
    let s = m.input_size;
    let resized;
    let img = if img.width() == s && img.height() == s {
        img
    } else {
        resized = image::imageops::resize(img, s, s, image::imageops::FilterType::CatmullRom);
        &resized
    };
    let plane = (s * s) as usize;
    let order = match m.channel_order {
        ChannelOrder::Rgb => [0, 1, 2],
        ChannelOrder::Bgr => [2, 1, 0],
    };
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * m.std[c]));
    let shift: [f32; 3] = std::array::from_fn(|c| m.mean[c] / m.std[c]);
    for (i, px) in img.pixels().enumerate() {
        for (c, &src) in order.iter().enumerate() {
            out[c * plane + i] = px.0[src] as f32 * scale[c] - shift[c];
        }
    }
}

/// The patch tokens `1..T` of image `i` of a `[B, T, D]` output, layer-normalised per
/// token when the manifest asks for it.
fn image_tokens(m: &Manifest, data: &[f32], i: usize, t: usize, d: usize) -> Vec<f32> {
    let mut tok = data[(i * t + 1) * d..(i + 1) * t * d].to_vec();
    if m.token_norm {
        tokens::layer_norm(&mut tok, d);
    }
    tok
}

/// Pools a raw output to `n` L2-normalised vectors of the manifest's `dim` (see
/// [`Pooling`]), projected by the fitted transform when it has a global projection.
pub fn pool(
    m: &Manifest,
    dims: &[i64],
    data: &[f32],
    n: usize,
    fitted: Option<&Fitted>,
    masks: &[Option<Vec<bool>>],
) -> std::result::Result<Vec<Vec<f32>>, String> {
    let mismatch = || {
        format!(
            "output shape {dims:?} does not fit pooling {:?} with dim {}",
            m.pooling, m.dim
        )
    };
    let mut out = Vec::with_capacity(n);
    match (m.pooling, dims) {
        (Pooling::None, [b, dd]) if *b as usize == n && *dd as usize == m.dim => {
            out.extend(data.chunks_exact(m.dim).take(n).map(|v| v.to_vec()));
        }
        (Pooling::Cls | Pooling::Mean | Pooling::Gem | Pooling::Vlad, [b, t, dd])
            if *b as usize == n && *t >= 2 =>
        {
            let (t, d) = (*t as usize, *dd as usize);
            let g = tokens::grid_side(t - 1);
            let mask = match (m.circle, g) {
                (true, Some(g)) => Some(tokens::circle_mask(g)),
                (true, None) => {
                    return Err(format!("{} patch tokens are not a square grid", t - 1))
                }
                _ => None,
            };
            for i in 0..n {
                if m.pooling == Pooling::Cls {
                    out.push(data[i * t * d..(i * t + 1) * d].to_vec());
                    continue;
                }
                let tok = image_tokens(m, data, i, t, d);
                let mask = tokens::and_masks(mask.clone(), masks.get(i).cloned().flatten());
                out.push(pool_tokens(m, &tok, d, mask.as_deref(), fitted)?);
            }
        }
        _ => return Err(mismatch()),
    }
    out.into_iter()
        .map(|v| finish_vector(m, v, fitted))
        .collect()
}

/// Pools one image's patch tokens (`n x d`, normalised as the manifest asks) with the
/// manifest's pooling over the kept tokens (not projected yet).
pub fn pool_tokens(
    m: &Manifest,
    tok: &[f32],
    d: usize,
    mask: Option<&[bool]>,
    fitted: Option<&Fitted>,
) -> std::result::Result<Vec<f32>, String> {
    Ok(match m.pooling {
        Pooling::Mean => tokens::mean(tok, d, mask),
        Pooling::Gem => tokens::gem(tok, d, mask),
        Pooling::Vlad => {
            let c = fitted
                .and_then(|f| f.get(tokens::VLAD_CENTRES))
                .filter(|c| c.cols == d)
                .ok_or("pooling vlad needs a fitted vocabulary of the tokens' dim")?;
            tokens::vlad(tok, d, c, mask)
        }
        p => return Err(format!("pooling {p:?} does not pool patch tokens")),
    })
}

/// The final vector of a pooled one: projected by the fitted transform when it has a
/// global projection, L2-normalised, of the manifest's dim.
pub fn finish_vector(
    m: &Manifest,
    mut v: Vec<f32>,
    fitted: Option<&Fitted>,
) -> std::result::Result<Vec<f32>, String> {
    if let Some(p) = fitted.and_then(|f| f.get(tokens::GLOBAL_PROJ)) {
        if p.cols != v.len() {
            return Err(format!(
                "the fitted projection takes {} values, not {}",
                p.cols,
                v.len()
            ));
        }
        v = tokens::project(&v, fitted.and_then(|f| f.get(tokens::GLOBAL_MEAN)), p);
    }
    if v.len() != m.dim {
        return Err(format!(
            "the model gives {} values, its manifest says dim {}",
            v.len(),
            m.dim
        ));
    }
    if !normalise(&mut v) {
        return Err("model produced a zero or non-finite vector".into());
    }
    Ok(v)
}

/// The patch descriptors of `n` images from a `[B, T, D]` output (see
/// [`tokens::patch_descriptors`]); the fitted transform must hold the patch projection.
pub fn patches(
    m: &Manifest,
    dims: &[i64],
    data: &[f32],
    n: usize,
    fitted: Option<&Fitted>,
    masks: &[Option<Vec<bool>>],
) -> std::result::Result<Vec<Patches>, String> {
    let [b, t, d] = dims else {
        return Err(format!("patch output shape {dims:?} is not [B, T, D]"));
    };
    let (t, d) = (*t as usize, *d as usize);
    let grid = tokens::grid_side(t.saturating_sub(1))
        .filter(|_| *b as usize == n)
        .ok_or_else(|| format!("patch output shape {dims:?} has no square patch grid"))?;
    let mean = fitted
        .and_then(|f| f.get(tokens::PATCH_MEAN))
        .filter(|mu| mu.cols == d && (mu.rows == 1 || mu.rows == t - 1))
        .ok_or("patch descriptors need fitted mean tokens of the tokens' dim")?;
    let proj = fitted.and_then(|f| f.get(tokens::PATCH_PROJ));
    if proj.is_some_and(|p| p.cols != d) {
        return Err("the fitted patch projection does not fit the tokens' dim".into());
    }
    let pd = proj.map_or(d, |p| p.rows);
    Ok((0..n)
        .map(|i| {
            let mut data =
                tokens::patch_descriptors(&image_tokens(m, data, i, t, d), d, mean, proj);
            // Patches outside the photo get no descriptor (zeros match nothing).
            if let Some(Some(valid)) = masks.get(i) {
                for (desc, ok) in data.chunks_exact_mut(pd).zip(valid) {
                    if !ok {
                        desc.fill(0);
                    }
                }
            }
            Patches {
                grid,
                dim: pd,
                data,
            }
        })
        .collect())
}

/// L2-normalises in place; false if the vector is zero or not finite.
pub fn normalise(v: &mut [f32]) -> bool {
    tokens::normalise(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(pooling: Pooling, dim: usize) -> Manifest {
        Manifest {
            id: "t".into(),
            model: "m.onnx".into(),
            input: None,
            input_size: 2,
            channel_order: ChannelOrder::Rgb,
            mean: [0.5, 0.5, 0.5],
            std: [0.25, 0.5, 1.0],
            output: "o".into(),
            pooling,
            dim,
            token_norm: false,
            circle: false,
            patch_output: None,
            transform: None,
            precision: None,
            provider: None,
        }
    }

    #[test]
    fn pooling_by_hand() {
        // One image, 3 tokens of dim 2: cls = (3,4) -> (0.6, 0.8); mean of (1,0),(1,2) = (1,1).
        let data = [3.0, 4.0, 1.0, 0.0, 1.0, 2.0];
        let cls = pool(&manifest(Pooling::Cls, 2), &[1, 3, 2], &data, 1, None, &[]).unwrap();
        assert!((cls[0][0] - 0.6).abs() < 1e-6 && (cls[0][1] - 0.8).abs() < 1e-6);
        let mean = pool(&manifest(Pooling::Mean, 2), &[1, 3, 2], &data, 1, None, &[]).unwrap();
        let r = std::f32::consts::FRAC_1_SQRT_2;
        assert!((mean[0][0] - r).abs() < 1e-6 && (mean[0][1] - r).abs() < 1e-6);
        // GeM p=3 of (1,1) and (0->1e-6, 2): ((1+1)/2)^(1/3)=1, ((1e-18+8)/2)^(1/3)=1.5874
        let gem = pool(&manifest(Pooling::Gem, 2), &[1, 3, 2], &data, 1, None, &[]).unwrap();
        let (a, b) = (1.0f32, 4f32.cbrt());
        let n = (a * a + b * b).sqrt();
        assert!((gem[0][0] - a / n).abs() < 1e-5 && (gem[0][1] - b / n).abs() < 1e-5);
        assert!(pool(&manifest(Pooling::Cls, 3), &[1, 3, 2], &data, 1, None, &[]).is_err());
        assert!(pool(
            &manifest(Pooling::None, 2),
            &[1, 2],
            &[0.0, 0.0],
            1,
            None,
            &[]
        )
        .is_err());
    }

    #[test]
    fn preprocess_normalises_per_channel() {
        let m = manifest(Pooling::Cls, 2);
        let img = RgbImage::from_pixel(2, 2, image::Rgb([255, 0, 128]));
        let mut out = vec![0f32; 12];
        preprocess_into(&m, &img, &mut out);
        // (1 - 0.5)/0.25 = 2 ; (0 - 0.5)/0.5 = -1 ; (128/255 - 0.5)/1
        assert!(out[..4].iter().all(|v| (v - 2.0).abs() < 1e-6));
        assert!(out[4..8].iter().all(|v| (v + 1.0).abs() < 1e-6));
        assert!(out[8..]
            .iter()
            .all(|v| (v - (128.0 / 255.0 - 0.5)).abs() < 1e-6));
    }
}
