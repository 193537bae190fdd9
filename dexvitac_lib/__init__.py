"""DexViTac: human visuo-tactile-kinematic demonstrations to dexterous robot skills.

Stages (each a pure function of its input files, also a CLI subcommand of
``python -m dexvitac_lib``): collect -> align -> denoise -> retarget -> export -> train
-> evaluate. The data contract is in :mod:`dexvitac_lib.io.streams`.
"""
__version__ = "0.1.0"
