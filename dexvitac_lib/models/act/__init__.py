"""The ACT policy (paper Sec. III-D, stage 2), in LeRobot's three-file split:
``configuration`` (one validated config + presets), ``modeling`` (the CVAE ACT,
``select_action`` / ``reset``, temporal ensembling, save / load) and ``processor``
(normalisation from meta/stats.json)."""
from dexvitac_lib.models.act.configuration import ACTConfig, paper_config, tiny_config
from dexvitac_lib.models.act.modeling import ACTPolicy, TemporalEnsembler, load_policy, save_policy

__all__ = ["ACTConfig", "ACTPolicy", "TemporalEnsembler", "load_policy", "paper_config", "save_policy", "tiny_config"]
