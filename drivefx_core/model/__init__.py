"""The model layer: the extractor network with concrete settings, and what it is built from.

* :mod:`~drivefx_core.model.extractor` -- :class:`ConcreteExtractor`: adapter -> registered
  backbone -> projection, running with concrete speed settings (never ``"auto"``);
* :mod:`~drivefx_core.model.adapters` -- the input adapter (resize, grey -> RGB, normalise);
* :mod:`~drivefx_core.model.norm` -- what BatchNorm does under PPO;
* :mod:`~drivefx_core.model.weights` -- finding and loading local pretrained weights.

Nothing here measures or decides: deciding ``"auto"`` is the runtime layer's job
(:mod:`drivefx_core.speed`), and SB3's class (:class:`drivefx_core.extractor.DrivefxExtractor`)
sits above both.
"""
