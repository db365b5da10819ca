"""drivefx's built-in backbones, each module a plugin of the ``drivefx`` entry-point group.

- :mod:`drivefx_plugins.sam_msnet`: the paper's network (spatial attention + multi-scale
  branches) and its ablations;
- :mod:`drivefx_plugins.classic`: ``nature_cnn`` (DQN/SB3) and ``impala_cnn``;
- :mod:`drivefx_plugins.torchvision_models`: ``resnet18``, ``mobilenet_v3_small``,
  ``squeezenet1_1`` with optional ImageNet weights;
- :mod:`drivefx_plugins.timm_models`: a curated set of small timm backbones and
  ``timm/<any model>``.

They register exactly like third-party plugins (``pyproject.toml``); drivefx_core never
imports this package.
"""
