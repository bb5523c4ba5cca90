"""Domain randomisation of the input view: the robot stays, its surroundings change."""

import torch

from njf_model.augment import randomise_input


def _scene(batch: int = 4, height: int = 24, width: int = 32):
    generator = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    table = ((xx // 4 + yy // 4) % 2 * 150 + 50).to(torch.uint8)  # a checkered table
    images = torch.stack([table, table // 2, table // 3], dim=-1).expand(batch, height, width, 3).clone()
    masks = torch.zeros(batch, height, width, dtype=torch.bool)
    masks[:, 8:16, 10:20] = True
    images[masks] = torch.tensor([200, 30, 30], dtype=torch.uint8)
    return images, masks, generator


def test_nothing_changes_at_probability_zero():
    images, masks, generator = _scene()
    out = randomise_input(images, masks, generator, background_probability=0.0, patch_probability=0.0)
    assert torch.equal(out, images)


def test_replaced_background_keeps_the_robot_and_changes_the_rest():
    images, masks, generator = _scene()
    out = randomise_input(images, masks, generator, background_probability=1.0, patch_probability=0.0)
    assert torch.equal(out[masks], images[masks])
    assert (out[~masks] != images[~masks]).any(dim=-1).float().mean() > 0.5


def test_recoloured_background_keeps_its_pattern_and_the_robot():
    images, masks, generator = _scene()
    out = randomise_input(images, masks, generator, background_probability=0.0, patch_probability=0.0,
                          recolour_probability=1.0)
    assert torch.equal(out[masks], images[masks])
    assert not torch.equal(out[~masks], images[~masks])
    for b in range(images.shape[0]):
        before = images[b][~masks[b]].float().mean(dim=-1)
        after = out[b][~masks[b]].float()
        # The checkers survive: the new colours are a fixed map of the old brightness, so every
        # square of one checker colour gets one and the same new colour.
        dark, light = after[before < before.mean()], after[before >= before.mean()]
        assert torch.allclose(dark, dark[0].expand_as(dark), atol=1)
        assert torch.allclose(light, light[0].expand_as(light), atol=1)


def test_recolouring_off_keeps_the_random_stream():
    images, masks, _ = _scene()
    first = randomise_input(images, masks, torch.Generator().manual_seed(3), background_probability=0.5,
                            patch_probability=0.5)
    second = randomise_input(images, masks, torch.Generator().manual_seed(3), background_probability=0.5,
                             patch_probability=0.5, recolour_probability=0.0)
    assert torch.equal(first, second)

