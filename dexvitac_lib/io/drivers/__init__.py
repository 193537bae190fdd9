"""Device adapters. Each real device and its simulated or recorded stand-in is a
:class:`~dexvitac_lib.io.drivers.base.Source` of :class:`~dexvitac_lib.io.streams.Sample`."""
