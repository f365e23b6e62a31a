import pytest
import torch

from aed_rl.analysis.reconstruction import plot_reconstructions, reconstruction_errors
from aed_rl.modules.video_vae import ConvVideoVAE


class BackgroundOnlyVAE:
    """Decodes every frame to black: what a VAE does that keeps the static scene and drops what moves."""

    image_size = 4

    def encode(self, frames):
        return frames

    def decode(self, latents):
        return torch.zeros(latents.shape, dtype=torch.float32)

    def latent_tokens(self, width):
        return 1


def test_a_vae_that_drops_what_moves_has_all_its_error_on_the_moving_pixels():
    # three black frames of one task, each with one white pixel elsewhere: the median frame is black
    frames = torch.zeros(3, 3, 4, 8, dtype=torch.uint8)
    for i in range(3):
        frames[i, :, 0, i] = 255
    e = reconstruction_errors(BackgroundOnlyVAE(), frames, torch.zeros(3, dtype=torch.long))
    # in [-1, 1] units a white pixel drawn black is off by 2 in every channel: squared error 4
    assert (e.moving, e.static, e.moving_fraction, e.frames) == (4.0, 0.0, 1 / 32, 3)
    assert e.all == pytest.approx(4 / 32)


def test_errors_of_a_real_vae_split_the_mean_by_the_moving_fraction(tmp_path):
    torch.manual_seed(0)
    vae = ConvVideoVAE(8, latent_channels=4, width=8, stages=2).freeze()
    frames = torch.randint(0, 256, (10, 3, 8, 16), dtype=torch.uint8)
    tasks = torch.tensor([0] * 5 + [1] * 5)
    e = reconstruction_errors(vae, frames, tasks, samples=6, batch_size=4)
    assert e.frames == 6 and e.latent_tokens == 8 and 0 < e.moving_fraction < 1
    assert e.all == pytest.approx(e.moving_fraction * e.moving + (1 - e.moving_fraction) * e.static, rel=1e-5)
    with pytest.raises(ValueError, match=r"uint8 frames \[N, 3, S, W\] and groups \[N\]"):
        reconstruction_errors(vae, frames.float(), tasks)
    assert plot_reconstructions({"vae": vae}, frames[:2], tmp_path / "r.png").stat().st_size > 0
