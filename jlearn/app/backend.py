"""The JAX process a job runs in: platform, memory, XLA's CPU code generation and the
persistent caches, set before JAX starts a backend, and the backend started early so that
one that cannot start is named as the setting it came from."""

import os
from typing import Optional

from jlearn.app.paths import hydra_config
from jlearn.app.schemas import ConfigError, JaxConf

BASIC_LAUNCHER = "hydra._internal.core_plugins.basic_launcher.BasicLauncher"


NO_CPU_FUSION_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
# The first jaxlib whose XLA does not know that flag (tried: 0.10.2 and 0.11.0 know it, 0.11.1
# and 0.11.2 do not; a removed flag does not return). An unknown flag in XLA_FLAGS aborts the
# process when the first backend starts, so the flag is set only where it is known.
CPU_FUSION_FLAG_REMOVED_IN = (0, 11, 1)


def _jaxlib_version() -> tuple:
    from jaxlib.version import __version_info__  # the version only: no backend, no XLA_FLAGS

    return tuple(__version_info__)


def jaxlib_version_text() -> str:
    return ".".join(map(str, _jaxlib_version()))


def cpu_fusion_flag_known(version: Optional[tuple] = None) -> bool:
    """Whether XLA in jaxlib `version` (default: the installed one) knows
    --xla_cpu_use_fusion_emitters (CPU_FUSION_FLAG_REMOVED_IN)."""
    v = _jaxlib_version() if version is None else version
    return tuple(int(p) for p in v[:3]) < CPU_FUSION_FLAG_REMOVED_IN


def cpu_fusion_flag(enabled: Optional[bool], kind: Optional[str]) -> None:
    """Turn XLA's CPU fusion emitters off through XLA_FLAGS where `enabled` is false, or
    null for the pose experiment (JaxConf.cpu_fusion_emitters), if this jaxlib knows the flag
    (null on one that does not: the emitters stay on); acts before a backend starts, and a
    flag already in XLA_FLAGS wins, unless this jaxlib does not know it: then a ConfigError
    names it instead of XLA aborting the process."""
    off = enabled is False or (enabled is None and kind == "reach_pose")
    flags = os.environ.get("XLA_FLAGS", "")
    known = cpu_fusion_flag_known()
    name = NO_CPU_FUSION_EMITTERS.split("=")[0]
    if name in flags and not known:
        raise ConfigError(f"XLA_FLAGS holds {name}, which jaxlib {jaxlib_version_text()} does "
                          f"not know (XLA would abort at its first backend): remove it, and set "
                          f"jax.cpu_fusion_emitters instead, got XLA_FLAGS={flags!r}")
    if off and known and name not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {NO_CPU_FUSION_EMITTERS}".strip()


def setup_jax(jc: JaxConf, launcher: Optional[str] = None, kind: Optional[str] = None) -> None:
    """Memory, platform, CPU code generation and persistent-cache settings; the env vars
    only act before a backend starts.

    Under a multi-process launcher (anything but the basic one) XLA does not preallocate
    GPU memory unless jax.preallocate says so. The cache dir is left alone if already set.
    kind: the experiment (reach | reach_pose | drive), for jax.cpu_fusion_emitters.
    """
    cpu_fusion_flag(jc.cpu_fusion_emitters, kind)
    if launcher is None:
        hc = hydra_config()
        launcher = hc.launcher.get("_target_", BASIC_LAUNCHER) if hc is not None else None
    multi = launcher is not None and launcher != BASIC_LAUNCHER
    if jc.preallocate is not None or multi:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE",
                              "true" if jc.preallocate else "false")
    import jax

    if jc.platforms and not jax.config.jax_platforms:  # JAX_PLATFORMS in the env wins
        try:
            jax.config.update("jax_platforms", jc.platforms)
        except Exception:  # backends already initialised: keep them
            pass
    if jc.cache_dir and not jax.config.jax_compilation_cache_dir:
        path = os.path.expanduser(jc.cache_dir)
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)



def start_backend(platforms: Optional[str]) -> None:
    """Start JAX's backend now, so that a platform that cannot start is named as the
    setting it came from (ConfigError) before anything else runs."""
    import jax

    try:
        jax.devices()
    except RuntimeError as e:
        env = os.environ.get("JAX_PLATFORMS")
        where = f"JAX_PLATFORMS={env!r} (environment)" if env else f"jax.platforms={platforms!r}"
        raise ConfigError(f"{where}: no backend starts: {e}") from None

