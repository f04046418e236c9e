"""Policies as ONNX graphs, and a policy that runs them with ONNX Runtime (the car's ``--engine onnx``).

The graph is the whole deterministic policy of :class:`~snowlane.agents.registry.Policy`: the vector
normalisation, the encoder, the actor, the clip and the map to the env's action bounds. Its inputs
and outputs:

* ``vector`` (1, D) float32, the raw vector observation (with the policy's last commands at its end for a
  policy trained with an action history: :class:`OnnxPolicy` appends them, as ``Policy`` does); ``image`` (1, H, W, C) uint8 for image
  policies (AR-CADPG), as the env gives it;
* ``state_in`` (1, 1, H) float32 for the recurrent agent (AR-RDPG), the hidden state made explicit
  (``state_out`` is the next one; an LSTM adds ``cell_in``/``cell_out``);
* ``action`` (1, 2) in the env's units; AR-CADPG also ``attention`` (1, H', W'), its CBAM map.

The same files go to TensorRT on a Jetson (``trtexec --onnx=policy.onnx --fp16``); that path is not
tested here.
"""

from __future__ import annotations

import copy
import io
import warnings

import numpy as np
import torch
from torch import nn

from snowlane.contract.engine import ort_session

OPSET = 17


class PolicyGraph(nn.Module):
    """The deterministic policy of an agent as one module with explicit inputs (see the module docstring)."""

    def __init__(self, agent):
        super().__init__()
        self.encoder, self.actor = agent.nets["encoder"], agent.nets["actor"]
        self.recurrent = hasattr(self.encoder, "step")
        self.lstm = self.recurrent and self.encoder.kind == "lstm"
        self.image = agent.spec.image_shape is not None
        self.register_buffer("mean", torch.as_tensor(agent.norm.mean))
        self.register_buffer("std", torch.as_tensor(agent.norm.std))
        self.register_buffer("low", torch.as_tensor(np.asarray(agent.low, np.float32)))
        self.register_buffer("high", torch.as_tensor(np.asarray(agent.high, np.float32)))

    def forward(self, *inputs):
        inputs = list(inputs)
        image = inputs.pop(0) if self.image else None
        vec = (inputs.pop(0) - self.mean) / self.std
        extra = []
        if self.recurrent:
            state = (inputs[0], inputs[1]) if self.lstm else inputs[0]
            h, state = self.encoder.step(vec, state)
            extra = list(state) if self.lstm else [state]
        elif self.image:
            h = self.encoder(image.permute(0, 3, 1, 2), vec)
            extra = [self.encoder.last_attention]
        else:
            h = self.encoder(None, vec)
        a = torch.clamp(self.actor(h), -1.0, 1.0)
        return (self.low + (a + 1.0) * 0.5 * (self.high - self.low), *extra)

    def names(self) -> tuple[list[str], list[str]]:
        ins = (["image"] if self.image else []) + ["vector"]
        outs = ["action"]
        if self.recurrent:
            ins += ["state_in", "cell_in"] if self.lstm else ["state_in"]
            outs += ["state_out", "cell_out"] if self.lstm else ["state_out"]
        elif self.image:
            outs.append("attention")
        return ins, outs


def policy_example(agent) -> tuple:
    """Example inputs of :class:`PolicyGraph` (zeros of the right shapes and types)."""
    spec, out = agent.spec, []
    if spec.image_shape is not None:
        out.append(torch.zeros((1, *spec.image_shape), dtype=torch.uint8))
    out.append(torch.zeros((1, spec.vector_dim)))
    if hasattr(agent.nets["encoder"], "step"):
        state = agent.initial_state()
        out += list(state) if isinstance(state, tuple) else [state]
    return tuple(out)


def export_policy_onnx(agent) -> bytes:
    """The ONNX bytes of an agent's deterministic policy."""
    graph = PolicyGraph(agent).eval()
    ins, outs = graph.names()
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice and RNN warnings
        torch.onnx.export(graph, policy_example(agent), buf, dynamo=False, opset_version=OPSET, input_names=ins,
                          output_names=outs)
    return buf.getvalue()


class OnnxPolicy:
    """:class:`~snowlane.agents.registry.Policy`'s interface (``reset``, ``__call__``, ``sent``, ``attention_map``,
    ``observation``, ``image_size``, ``name``) on an ONNX graph run by ONNX Runtime."""

    def __init__(self, policy, model: bytes | None = None, threads: int = 1):
        agent = policy.agent
        self.observation, self.image_size, self.name = policy.observation, policy.image_size, policy.name
        self.spec = agent.spec
        self.session = ort_session(model or export_policy_onnx(agent), threads)
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.state: list[np.ndarray] = []
        self.history = copy.deepcopy(policy.history)  # the graph reads it in its vector, as the agent does
        self._attention = None
        self.reset()

    def reset(self) -> None:
        self.state = [np.zeros(i.shape, np.float32) for i in self.session.get_inputs() if i.name in ("state_in", "cell_in")]
        if self.history is not None:
            self.history.reset()

    def __call__(self, obs) -> np.ndarray:
        img, vec = self.spec.split(obs if self.history is None else self.history.observe(obs))
        feed = {"vector": np.asarray(vec, np.float32).reshape(1, -1)}
        if img is not None:
            feed["image"] = np.ascontiguousarray(img, np.uint8)[None]
        for name, s in zip(("state_in", "cell_in"), self.state):
            feed[name] = s
        out = dict(zip(self.outputs, self.session.run(self.outputs, feed)))
        self.state = [out[n] for n in ("state_out", "cell_out") if n in out]
        self._attention = out.get("attention")
        action = out["action"][0].astype(np.float32)
        if self.history is not None:
            self.history.push(action)
        return action

    def sent(self, action) -> None:
        if self.history is not None:
            self.history.replace(action)

    def attention_map(self):
        return None if self._attention is None else self._attention[0]
