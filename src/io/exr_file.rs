//! Single-channel f32 OpenEXR.

use super::atomic::write_atomic;
use super::limits::check_pixels;
use super::map::DisparityMap;
use anyhow::{bail, Context, Result};
use exr::prelude::*;
use std::path::Path;

/// Channel name written; readers also accept common alternatives.
const CHANNEL: &str = "Y";
const ACCEPTED: [&str; 5] = ["Y", "Z", "R", "disparity", "D"];

pub fn write_exr(path: &Path, map: &DisparityMap) -> Result<()> {
    let channel = AnyChannel::new(CHANNEL, FlatSamples::F32(map.data.clone()));
    let layer = Layer::new(
        (map.width, map.height),
        LayerAttributes::named("disparity"),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(vec![channel])),
    );
    let image = Image::from_layer(layer);
    write_atomic(path, |w| {
        image
            .write()
            .non_parallel()
            .to_buffered(w)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    })
}

/// Largest decoded size of all channels of a file (the reader decodes every
/// channel before picking one).
const MAX_DECODED_BYTES: u64 = 4 << 30;

/// Most bytes a compressed chunk can expand to per byte stored: deflate's
/// bound is about 1032, the other codecs' lower; the margin covers headers.
const MAX_EXPANSION: u64 = 2048;

/// Checks the sizes the headers claim before any pixel is decoded, so a
/// small file that claims a huge image is refused instead of allocated.
fn check_claimed_size(path: &Path) -> Result<()> {
    let file_len = super::limits::regular_file(path)?;
    let meta = exr::meta::MetaData::read_from_file(path, false)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("{}: not a readable OpenEXR file", path.display()))?;
    let what = path.display().to_string();
    let mut decoded = 0u64;
    for header in meta.headers.iter() {
        let (w, h) = (
            header.layer_size.width() as u64,
            header.layer_size.height() as u64,
        );
        check_pixels(w, h, &what)?;
        let bytes = (w * h).saturating_mul(header.channels.bytes_per_pixel as u64);
        let holds = match header.compression {
            exr::compression::Compression::Uncompressed => file_len,
            _ => file_len.saturating_mul(MAX_EXPANSION),
        };
        if bytes > holds {
            bail!("{what}: claims {w}x{h} pixels ({bytes} bytes of samples), more than a {file_len}-byte file can hold");
        }
        decoded = decoded.saturating_add(bytes);
    }
    if decoded > MAX_DECODED_BYTES {
        bail!("{what}: its channels would decode to {decoded} bytes, more than this tool accepts ({MAX_DECODED_BYTES})");
    }
    Ok(())
}

pub fn read_exr(path: &Path) -> Result<DisparityMap> {
    check_claimed_size(path)?;
    let decoded = super::panic_guard::catch(|| {
        read()
            .no_deep_data()
            .largest_resolution_level()
            .all_channels()
            .first_valid_layer()
            .all_attributes()
            .from_file(path)
    });
    let image = decoded
        .with_context(|| {
            format!(
                "{}: corrupt OpenEXR file (the decoder failed on it)",
                path.display()
            )
        })?
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("{}: not a readable OpenEXR file", path.display()))?;
    let layer = &image.layer_data;
    let size = layer.size;
    let channels = &layer.channel_data.list;
    let chosen = ACCEPTED
        .iter()
        .find_map(|name| channels.iter().find(|c| c.name.to_string() == *name))
        .or(if channels.len() == 1 {
            channels.first()
        } else {
            None
        });
    let Some(channel) = chosen else {
        let names: Vec<String> = channels.iter().map(|c| c.name.to_string()).collect();
        bail!(
            "{}: no disparity channel (found {:?}, expected one of {:?})",
            path.display(),
            names,
            ACCEPTED
        );
    };
    let data: Vec<f32> = channel.sample_data.values_as_f32().collect();
    if data.len() != size.width() * size.height() {
        bail!(
            "{}: channel size does not match the image size",
            path.display()
        );
    }
    Ok(DisparityMap::new(size.width(), size.height(), data))
}
