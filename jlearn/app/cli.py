"""The command line `jlearn` (and `python -m jlearn`): the Hydra application over
configs/, with the named sweeps on its search path and overrides of unknown keys named.
`jlearn --help` prints configs/config.yaml's help template (what a run does, where it
writes, the groups, examples) and the composed config."""

import contextlib
import sys
from typing import Any, Dict

import hydra
from omegaconf import DictConfig, OmegaConf

from jlearn.app.jobs import run_job
from jlearn.app.paths import CONFIG_DIR, SWEEPS_ARGS
from jlearn.app.schemas import ConfigError, no_key


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def hydra_main(cfg: DictConfig) -> Dict[str, Any]:
    """The Hydra application: one job of a composed config."""
    try:
        return run_job(cfg)
    except ConfigError as e:
        raise ConfigError(str(e)) from None


def unknown_key_message(cfg: DictConfig, key: str, override: str) -> str:
    """What an override of `key`, which the composed `cfg` lacks, gets told: the keys that
    exist where it points."""
    parent, _, name = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    return f"jlearn: {override}: {no_key(parent, name, node.keys() if isinstance(node, DictConfig) else ())}"


@contextlib.contextmanager
def unknown_keys_named():
    """Within it, a command-line override of a key the config lacks fails naming the keys
    that exist there (Hydra's own message suggests `+KEY=VALUE`, which the schemas reject
    too)."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    apply = getattr(ConfigLoaderImpl, "_apply_overrides_to_config", None)
    if apply is None:  # another Hydra: its own message
        yield
        return

    def named(overrides, cfg):
        try:
            apply(overrides, cfg)
        except ConfigCompositionException as e:
            key = getattr(e.__cause__, "full_key", None)
            if not isinstance(e.__cause__, (ConfigAttributeError, ConfigKeyError)) or not key:
                raise
            line = next((o.input_line for o in overrides if o.key_or_group == key
                         or o.key_or_group.startswith(key + ".")), key)
            raise ConfigCompositionException(unknown_key_message(cfg, key, line)) from None

    ConfigLoaderImpl._apply_overrides_to_config = staticmethod(named)
    try:
        yield
    finally:
        ConfigLoaderImpl._apply_overrides_to_config = staticmethod(apply)


def main() -> None:
    """`jlearn` and `python -m jlearn`: `hydra_main` with SWEEPS_DIR on the search path, so
    that `jlearn -cn NAME` runs the sweep NAME from any folder (in a checkout `-cd sweeps -cn
    NAME` too)."""
    sys.argv[1:1] = SWEEPS_ARGS
    with unknown_keys_named():
        hydra_main()
