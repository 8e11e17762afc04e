"""Every benchmark of the tool; each prints its numbers, and none asserts a time.

- `tasks`: `emboalign-viz bench tasks`, the component ablation over the six embedded tasks with the
  selection statistics against the injected defects (and the entry points of `optimize` / `rescore`).
- `tracking`: `bench tracking`, the tracker's 2D and the lifted 3D keypoint errors against the world's truth.
- `optimize`: `bench optimize`, the Eq. 6 solver against plain SLSQP with finite differences.
- `rescore`: `bench rescore`, re-scoring N lifted rollouts after a constraint edit.
- `viewer`: `bench viewer`, the app in headless Chromium: Apply -> costs shown, time slider -> scene.
- `gpu`: `emboalign-viz gpu-check`, each real model backend's throughput on a GPU.

Importing this package loads nothing; `viewer` loads viser and playwright only when it runs.
"""
