"""Multi-scale residual VQVAE: the VAR tokenizer for NSactor's condensed 2D feature maps.

The design follows VAR (Tian et al. 2024, FoundationVision/VAR ``models/vqvae.py``, ``models/quant.py``,
``models/basic_vae.py``): an LDM vq-f16 style conv encoder/decoder around a residual quantizer that
encodes one latent map ``f`` as K token maps of growing size ``pn x pn`` (``patch_nums``). At scale ``k``
the residual ``f - f_hat`` is area-downsampled to ``pn_k``, every vector is replaced by its nearest code,
the code map is bicubic-upsampled back to the latent size, passed through a residual conv ``phi`` and
added to ``f_hat``.

The module and parameter names of :class:`MultiScaleVQVAE` mirror VAR's ``VQVAE`` one for one, so the
public ``vae_ch160v4096z32.pth`` loads with strict key matching (:meth:`MultiScaleVQVAE.from_var_checkpoint`).
The code itself is our own.

The parts live beside it, as VAR splits them: the config in :mod:`nsactor.modules.vqvae_config`, the conv
encoder/decoder in :mod:`nsactor.modules.vqvae_blocks` (VAR ``basic_vae.py``), the quantizer with the scale
schedule and every conversion between token maps and the transformer's inputs in :mod:`nsactor.modules.quantizer`
(VAR ``quant.py``), the state-dict checks in :mod:`nsactor.modules.vqvae_weights`. Their public names are
re-exported here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn

from .quantizer import MultiScaleQuantizer, SoftTeacherInput, TeacherInput
from .vqvae_blocks import Decoder, Encoder
from .vqvae_config import VQVAEConfig
from .vqvae_weights import CheckpointMismatchError, _unwrap_state_dict, check_state_dict

__all__ = [
    "VQVAEConfig",
    "MultiScaleVQVAE",
    "MultiScaleQuantizer",
    "TeacherInput",
    "SoftTeacherInput",
    "CheckpointMismatchError",
    "check_state_dict",
]


class MultiScaleVQVAE(nn.Module):
    """VAR's multi-scale VQVAE: encoder, quant_conv, residual quantizer, post_quant_conv, decoder.

    Maps are ``[B, in_channels, image_size, image_size]`` floats in [-1, 1]. Children are registered in
    VAR's order with VAR's names, so ``state_dict()`` keys and shapes equal VAR's ``VQVAE`` for the
    default config (see ``tests/modules/var_vqvae_manifest.json``).

    Args:
        config: Hyperparameters; defaults to :meth:`VQVAEConfig.paper`.

    Examples:
        >>> vae = MultiScaleVQVAE(VQVAEConfig.cpu()).eval()
        >>> maps = torch.rand(2, 3, 64, 64) * 2 - 1
        >>> idx = vae.encode_to_indices(maps)
        >>> [i.shape[-1] for i in idx]
        [1, 2, 3, 4, 6, 8]
        >>> tuple(vae.decode_indices(idx).shape)
        (2, 3, 64, 64)
    """

    def __init__(self, config: VQVAEConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else VQVAEConfig()
        if not isinstance(config, VQVAEConfig):
            raise TypeError(f"config must be a VQVAEConfig, got {type(config).__name__}")
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)
        self.quantize = MultiScaleQuantizer(
            config.vocab_size, config.z_channels, config.patch_nums,
            beta=config.beta, quant_resi=config.quant_resi, share_quant_resi=config.share_quant_resi,
        )
        self.quant_conv = nn.Conv2d(config.z_channels, config.z_channels, kernel_size=3, padding=1)
        self.post_quant_conv = nn.Conv2d(config.z_channels, config.z_channels, kernel_size=3, padding=1)
        self.init_weights()

    @torch.no_grad()
    def init_weights(self) -> None:
        """Initialisation for training from scratch (VAR never released one; its weights are loaded).

        Every conv gets a variance-preserving ``N(0, 1/fan_in)`` and a zero bias. PyTorch's default
        (``kaiming_uniform(a=sqrt(5))``, variance ``1/(3 fan_in)``) shrinks the signal by 3x per plain conv,
        so the shortcut path through ~12 down/up-sampling convs carries almost nothing next to the
        GroupNorm-rescaled residual branches; measured on 64x64 maps with :meth:`VQVAEConfig.cpu`, the
        default init could not overfit 8 constant-colour maps in 100 Adam steps (MSE 0.068) while this
        one reached 0.007. The codebook keeps ``nn.Embedding``'s N(0, 1); pretraining re-seeds it from data.
        """
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="linear")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    # ---- encode / decode -----------------------------------------------------------------------
    def _check_images(self, images_BCHW: torch.Tensor) -> None:
        c = self.config
        if not isinstance(images_BCHW, torch.Tensor) or not images_BCHW.is_floating_point():
            raise TypeError(f"maps must be a float tensor, got {type(images_BCHW).__name__} "
                            f"{getattr(images_BCHW, 'dtype', '')}")
        if images_BCHW.dim() != 4 or images_BCHW.shape[1:] != (c.in_channels, c.image_size, c.image_size):
            raise ValueError(
                f"expected maps of shape [B, {c.in_channels}, {c.image_size}, {c.image_size}], "
                f"got {tuple(images_BCHW.shape)}"
            )

    def encode_features(self, images_BCHW: torch.Tensor) -> torch.Tensor:
        """Continuous latent ``f_BChw = quant_conv(encoder(x))`` [B, Cvae, h, w] (differentiable)."""
        self._check_images(images_BCHW)
        return self.quant_conv(self.encoder(images_BCHW))

    @torch.no_grad()
    def encode_to_indices(self, images_BCHW: torch.Tensor) -> list[torch.Tensor]:
        """Maps in [-1, 1] to one int64 ``[B, pn, pn]`` code map per scale (VAR ``img_to_idxBl``)."""
        return self.quantize.f_to_indices(self.encode_features(images_BCHW))

    def fhat_to_images(self, f_hat_BChw: torch.Tensor, *, clamp: bool = True) -> torch.Tensor:
        """Decode a quantized latent. ``clamp=True`` clamps to [-1, 1] like VAR (zero gradient outside);
        pass ``clamp=False`` when a loss on the decoded map must reach ``f_hat``."""
        out = self.decoder(self.post_quant_conv(f_hat_BChw))
        return out.clamp(-1.0, 1.0) if clamp else out

    def decode_indices(self, indices: Sequence[torch.Tensor], *, clamp: bool = True) -> torch.Tensor:
        """Per-scale code maps to maps in [-1, 1] (VAR ``idxBl_to_img`` with ``last_one=True``)."""
        return self.fhat_to_images(self.quantize.indices_to_fhat(indices), clamp=clamp)

    def forward(
        self, images_BCHW: torch.Tensor, *, return_hits: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor] | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tokenizer training pass: ``(recon, vq_loss)``, plus the per-scale hits ``[S, V]`` if asked.

        ``recon`` is unclamped so the reconstruction loss keeps its gradient everywhere.
        """
        f_hat, vq_loss, hits_SV = self.quantize(self.encode_features(images_BCHW))
        recon = self.fhat_to_images(f_hat, clamp=False)
        return (recon, vq_loss, hits_SV) if return_hits else (recon, vq_loss)

    # ---- checkpoints ---------------------------------------------------------------------------
    def load_var_state_dict(self, state_dict: Mapping[str, torch.Tensor], source: str = "state dict", *,
                            assign: bool = False) -> None:
        """Strictly load a VAR-format state dict, raising :class:`CheckpointMismatchError` on any mismatch.

        One tolerance, VAR's own (``VQVAE.load_state_dict``): ``quantize.ema_vocab_hit_SV`` may have a
        different number of scales (a tokenizer reused with another schedule); it holds usage statistics
        only, so it is reset to zeros of our shape. ``assign=True`` adopts the (float32-cast) tensors
        instead of copying, for a model built on the meta device.
        """
        state_dict = dict(state_dict)
        key, ours = "quantize.ema_vocab_hit_SV", self.quantize.ema_vocab_hit_SV
        theirs = state_dict.get(key)
        if isinstance(theirs, torch.Tensor) and theirs.dim() == 2 and theirs.shape != ours.shape \
                and theirs.shape[1] == ours.shape[1]:
            state_dict[key] = torch.zeros(ours.shape, dtype=torch.float32)
        check_state_dict(self, state_dict, source)
        if assign:
            state_dict = {k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()}
        self.load_state_dict(state_dict, strict=True, assign=assign)

    @classmethod
    def from_var_checkpoint(cls, path: str, config: VQVAEConfig | None = None) -> MultiScaleVQVAE:
        """Build a model and load VAR's ``vae_ch160v4096z32.pth`` (or any VAR-format file) from a local path.

        The file is a raw state dict in VAR's release (its train.py and demo call
        ``vae.load_state_dict(torch.load(path), strict=True)``; a public load-error log of the real file
        lists ``quantize.ema_vocab_hit_SV`` and ``quantize.quant_resi.qresi_ls.{0..3}.*`` among its keys).
        One nested under ``state_dict``/``model``/``vae``/``module`` is accepted too. Loaded with
        ``weights_only=True`` on CPU; the model is built on the meta device and adopts the loaded tensors.
        """
        obj = torch.load(path, map_location="cpu", weights_only=True)
        state_dict = _unwrap_state_dict(obj, str(path))
        with torch.device("meta"):  # skip the random init of ~109M parameters that are overwritten anyway
            model = cls(config if config is not None else VQVAEConfig())
        model.load_var_state_dict(state_dict, source=str(path), assign=True)
        return model
