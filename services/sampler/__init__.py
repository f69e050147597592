"""CVAE candidate sampler (paper Section 4.2): differentiable FK, data, model, training, sampler.

Pure modules (no Zenoh): :mod:`torch_fk`, :mod:`dataset`, :mod:`cvae`, :mod:`sampler`;
``python -m services.sampler.train`` retrains the shipped model in ``models/cvae/``.
"""
