"""Data-driven initialisation of the NMF basis and both NetVLADs by k-means over training features.

The untrained (or ImageNet) trunk is run on a sample of training keyframes (camera and depth images);
its local features initialise:
- the NMF basis Q: k-means (K clusters) of the raw non-negative features (centroids of non-negative
  points are non-negative, so Q starts as K typical feature vectors);
- NetVLAD on the features: k-means of the L2-normalised features (centroids c_k), alpha from the data;
- NetVLAD on P: k-means of the L2-normalised NMF coefficients solved with that basis.
"""
from __future__ import annotations

import faiss
import numpy as np
import torch
import torch.nn.functional as F

from stages.encoder.model import DEPTH, RGB, ModaLinkNet
from stages.encoder.netvlad import alpha_from_features


def _kmeans(x: np.ndarray, k: int, seed: int, niter: int = 20) -> np.ndarray:
    x = np.ascontiguousarray(x, np.float32)
    km = faiss.Kmeans(x.shape[1], k, niter=niter, seed=seed, verbose=False, min_points_per_centroid=1,
                      max_points_per_centroid=100000)
    km.train(x)
    return km.centroids.copy()


def _locations(fmap: torch.Tensor) -> torch.Tensor:
    return fmap.flatten(2).transpose(1, 2).reshape(-1, fmap.shape[1])


@torch.no_grad()
def init_clusters(net: ModaLinkNet, rgb_inputs: torch.Tensor, depth_inputs: torch.Tensor, seed: int = 0,
                  max_points: int = 20000) -> dict:
    """Initialise ``net.nmf`` and both NetVLADs from features of sample inputs (preprocessed tensors).

    Returns a small dict of what was done (point counts, alphas) for the training log.
    """
    was_training = net.training
    net.eval()
    dev = next(net.parameters()).device
    feats = torch.cat([_locations(net.features(rgb_inputs.to(dev), RGB)),
                       _locations(net.features(depth_inputs.to(dev), DEPTH))]).float().cpu()
    g = torch.Generator().manual_seed(seed)
    if len(feats) > max_points:
        feats = feats[torch.randperm(len(feats), generator=g)[:max_points]]
    K = net.nmf.basis.shape[0]
    # Drop all-zero locations: they carry no direction for the normalised k-means.
    alive = feats[feats.abs().sum(dim=1) > 0]
    alive = alive if len(alive) >= max(K, net.vlad_features.clusters) else feats + 1e-6
    Q = torch.from_numpy(_kmeans(alive.numpy(), K, seed))
    net.nmf.set_basis(Q)
    unit = F.normalize(alive, dim=1)
    c_feat = F.normalize(torch.from_numpy(_kmeans(unit.numpy(), net.vlad_features.clusters, seed + 1)), dim=1)
    a_feat = alpha_from_features(unit, c_feat)
    net.vlad_features.init_from_centroids(c_feat, a_feat)
    from stages.encoder.nmf import solve_p

    P = solve_p(alive[None], net.nmf.basis.detach().float().cpu(), net.nmf.iterations)[0]
    P_unit = F.normalize(P + 1e-9, dim=1)
    c_p = F.normalize(torch.from_numpy(_kmeans(P_unit.numpy(), net.vlad_nmf.clusters, seed + 2)), dim=1)
    a_p = alpha_from_features(P_unit, c_p)
    net.vlad_nmf.init_from_centroids(c_p, a_p)
    net.train(was_training)
    return {"points": int(len(alive)), "alpha_features": float(a_feat), "alpha_nmf": float(a_p)}
