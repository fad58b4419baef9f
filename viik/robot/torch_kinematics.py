"""Batched, differentiable forward kinematics and Jacobians in torch (pytorch-kinematics).

Training and export use these; inference uses the numpy chain of :mod:`viik.robot.chain`
(same URDF, same frames), so serving needs no torch.

Example:
    >>> import torch
    >>> from viik.robot import PANDA
    >>> kin = TorchKinematics(PANDA, dtype=torch.float64)
    >>> kin.tcp_transform(torch.zeros(2, 7, dtype=torch.float64)).shape
    torch.Size([2, 4, 4])
"""

from __future__ import annotations

import functools

import pytorch_kinematics as pk
import torch

from viik.robot import Robot

__all__ = ["TorchKinematics", "kinematics"]


class TorchKinematics:
    """A robot's TCP transform, link transforms and geometric Jacobian, batched in torch."""

    def __init__(self, robot: Robot, dtype: torch.dtype = torch.float32, device: str = "cpu") -> None:
        self.robot = robot
        self.dtype = dtype
        self.device = device
        self.chain = pk.build_chain_from_urdf(robot.urdf).to(dtype=dtype, device=device)
        self.tcp_chain = pk.build_serial_chain_from_urdf(robot.urdf, robot.tcp_link).to(dtype=dtype, device=device)
        if list(self.tcp_chain.get_joint_parameter_names()) != list(robot.joint_names):
            raise RuntimeError(f"{robot.name}: URDF joint order does not match the robot's joint names")

    def _tensor(self, q) -> torch.Tensor:
        return torch.as_tensor(q, dtype=self.dtype, device=self.device).reshape(-1, self.robot.dof)

    def tcp_transform(self, q) -> torch.Tensor:
        """(N, 4, 4) TCP transforms in the base frame for (N, dof) joint angles."""
        return self.tcp_chain.forward_kinematics(self._tensor(q)).get_matrix()

    def link_transforms(self, q) -> torch.Tensor:
        """(N, L, 4, 4) transforms of every link in the robot's ``link_names``."""
        frames = self.chain.forward_kinematics(self._tensor(q))
        return torch.stack([frames[name].get_matrix() for name in self.robot.link_names], dim=1)

    def jacobian(self, q) -> torch.Tensor:
        """(N, 6, dof) geometric Jacobian of the TCP, rows [v; omega] in the base frame."""
        return self.tcp_chain.jacobian(self._tensor(q))

    def tcp_pose_and_jacobian(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """TCP transforms (N, 4, 4) and Jacobians (N, 6, dof) in one call."""
        q = self._tensor(q)
        return self.tcp_chain.forward_kinematics(q).get_matrix(), self.tcp_chain.jacobian(q)


@functools.lru_cache(maxsize=8)
def kinematics(robot: Robot, dtype: torch.dtype = torch.float32) -> TorchKinematics:
    """A shared :class:`TorchKinematics` per robot and dtype (building the chain parses the URDF)."""
    return TorchKinematics(robot, dtype)
