"""Physically verified semantic distillation (paper sec. IV-C, Algorithm 2) and Experiment 1.

Pipeline (docs/distillation.md):

- :mod:`keyframes`: drive ``keyframes`` episodes to interactive keyframes (image, clip, ego,
  objects, privileged scene, world snapshot);
- :mod:`teachers`: teachers proposing s* (``privileged`` rules on ground truth, ``cloud``);
- :mod:`verify`: closed-loop SMPC rollouts from the snapshot, feasibility, score, labels;
- :mod:`build`: ``eamp dataset build`` (multiprocess, resumable, manifest + card);
- :mod:`dataset`: reading a built dataset; :mod:`train`: ``eamp train student``;
- :mod:`exp1`: ``eamp bench exp1`` (Table II, Fig. 4).
"""
