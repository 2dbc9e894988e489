//! What the config-key tests share: a config file's TOML over the base config, and a value
//! that parses but is refused naming its key.

use vs_experiment::config::RunConfig;
use vs_experiment::validate::ConfigError;

/// The config file `text` applied onto the base config.
pub fn config(text: &str) -> RunConfig {
    RunConfig::from_toml(text).unwrap_or_else(|e| panic!("{text}: {e}"))
}

/// The validation error of the config file `text`, which parses: it names `key`, in its
/// field and in its message.
pub fn refused(text: &str, key: &str) -> ConfigError {
    let e = config(text).validate().unwrap_err();
    assert_eq!(e.key, key, "{text}: {e}");
    assert!(e.to_string().contains(key), "{e}");
    e
}
