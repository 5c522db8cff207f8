"""The drive contract: what the virtual drive and any host must agree on (``drive-model.md``).

The firmware and node implement it; the tuner (``tuner_host``) relies on it and imports nothing else of
``drive_emulator`` (``servo-tune demo``, which starts an emulator, is the one exception). It holds:

- ``timing``: the fixed time base (16 kHz current loop, 4 kHz velocity loop);
- ``bus``: object addresses, units and scaling, COB-ID bases, store/restore signatures, CiA 402 state
  codes, fault bits, excitation end reasons;
- ``filters``: the current setpoint filters' transfer functions and their discrete form;
- ``excitation``: the excitation sequences (the PRBS a host regenerates bit for bit);
- ``stream``: the codec of the 4 kHz velocity stream;
- ``current_loop``: the current-loop design the drive reports;
- ``plant``, ``dynamics``, ``model``: plant files, their exact discrete dynamics, the linear loop model;
- ``resources``: the published files shipped in ``data/`` (EDS, DBC) and the packaged plant files.

Its modules import only the standard library, numpy, scipy, python-can and each other, so a host
installs the contract without numba or the firmware (``tests/test_contract_boundary.py`` checks it).
"""
