"""Training objectives of the model zoo (one module per model family)."""
from .vaegan import (LPIPS, VAEGANLoss, d_adversarial_loss, feature_matching_loss, g_adversarial_loss,
                     kl_per_pixel, load_lpips, mse_loss, r1_penalty, resolve_perceptual)

__all__ = ["LPIPS", "VAEGANLoss", "d_adversarial_loss", "feature_matching_loss", "g_adversarial_loss",
           "kl_per_pixel", "load_lpips", "mse_loss", "r1_penalty", "resolve_perceptual"]
