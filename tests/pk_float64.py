"""pytorch-kinematics in float64, the independent check of calbench's URDF export (its own loader is float32)."""

from __future__ import annotations

import pytorch_kinematics as pk
import torch


def pk_float64_chain(data: bytes, end_link: str) -> pk.SerialChain:
    """pytorch-kinematics's kinematics of a URDF in float64: its own parser (``pk.URDF``, which
    keeps Python floats), its own rpy conversion (``quaternion_from_euler(rpy, "sxyz")``, as its
    loader) and FK, with the tree built as ``pk.urdf._build_chain_recurse`` builds it but with
    every tensor float64 (its loader casts the origins to float32, see
    test_pytorch_kinematics_loader_is_float32). Links' own origins (visuals) play no part in FK."""
    robot = pk.URDF.from_xml_string(data)
    f64 = torch.float64

    def offset(origin) -> pk.Transform3d | None:
        if origin is None:
            return None
        rot = pk.quaternion_from_euler(torch.tensor(origin.rpy, dtype=f64), "sxyz")
        return pk.Transform3d(rot=rot, pos=origin.xyz, dtype=f64)

    def frame(link: str, joint: pk.Joint) -> pk.Frame:
        node = pk.Frame(link, link=pk.Link(link), joint=joint)
        for j in robot.joints:
            if j.parent == link:
                node.add_child(frame(j.child, pk.Joint(j.name, offset=offset(j.origin), axis=j.axis, dtype=f64,
                                                       joint_type=pk.urdf.JOINT_TYPE_MAP[j.type])))
        return node

    root = frame(robot.get_root(), pk.Joint(dtype=f64))
    return pk.SerialChain(pk.Chain(root, dtype=f64), end_link, dtype=f64)


def pk_frames(chain: pk.SerialChain, q: torch.Tensor) -> torch.Tensor:
    """``(N, 4, 4)`` float64 with the translation in mm."""
    matrix = chain.forward_kinematics(q).get_matrix().to(torch.float64).clone()
    matrix[:, :3, 3] *= 1000.0
    return matrix
