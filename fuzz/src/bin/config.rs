//! Model config JSON (weights-spec/configs, the metadata of converted weights):
//! `Config::from_json` + `validate`, the derived stage settings, and `Spec::from_config_json`.
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let text = stereoflow_fuzz::text(data);
        if let Ok(cfg) = stereoflow::engine::config::Config::from_json(&text) {
            if cfg.validate().is_ok() {
                let _ = cfg.stage1_settings().clip();
                let _ = cfg.stage2_settings().clip();
                let _ = cfg.stage1_level_offset();
                let _ = cfg.stage1_candidates();
            }
        }
        let _ = stereoflow::weights::manifest::Spec::from_config_json(&text);
    });
}
