"""Official-layout -> diffusers-layout key conversion, used only to drive diffusers as a test oracle."""
import re


def wan_dit_to_diffusers(sd: dict) -> dict:
    out = {}
    for k, v in sd.items():
        n = k
        n = n.replace("time_embedding.0.", "condition_embedder.time_embedder.linear_1.")
        n = n.replace("time_embedding.2.", "condition_embedder.time_embedder.linear_2.")
        n = n.replace("text_embedding.0.", "condition_embedder.text_embedder.linear_1.")
        n = n.replace("text_embedding.2.", "condition_embedder.text_embedder.linear_2.")
        n = n.replace("time_projection.1.", "condition_embedder.time_proj.")
        n = n.replace(".self_attn.", ".attn1.").replace(".cross_attn.", ".attn2.")
        n = re.sub(r"\.(attn[12])\.([qkv])\.", r".\1.to_\2.", n)
        n = re.sub(r"\.(attn[12])\.o\.", r".\1.to_out.0.", n)
        n = n.replace(".ffn.0.", ".ffn.net.0.proj.").replace(".ffn.2.", ".ffn.net.2.")
        n = re.sub(r"\.norm3\.", ".norm2.", n)
        if n == "head.modulation":
            n = "scale_shift_table"
        n = n.replace(".modulation", ".scale_shift_table")
        n = n.replace("head.head.", "proj_out.")
        out[n] = v
    return out


def _res(prefix_new):
    return {"residual.0.gamma": f"{prefix_new}norm1.gamma", "residual.2.weight": f"{prefix_new}conv1.weight",
            "residual.2.bias": f"{prefix_new}conv1.bias", "residual.3.gamma": f"{prefix_new}norm2.gamma",
            "residual.6.weight": f"{prefix_new}conv2.weight", "residual.6.bias": f"{prefix_new}conv2.bias",
            "shortcut.weight": f"{prefix_new}conv_shortcut.weight", "shortcut.bias": f"{prefix_new}conv_shortcut.bias"}


def wan_vae_to_diffusers(sd: dict, num_res_blocks: int = 2) -> dict:
    out = {}
    for k, v in sd.items():
        n = None
        if k.startswith("conv1."):
            n = "quant_conv." + k[6:]
        elif k.startswith("conv2."):
            n = "post_quant_conv." + k[6:]
        else:
            side, rest = k.split(".", 1)
            blocks = "down_blocks" if side == "encoder" else "up_blocks"
            inner = "downsamples" if side == "encoder" else "upsamples"
            n_res = num_res_blocks if side == "encoder" else num_res_blocks + 1
            sampler = "downsampler" if side == "encoder" else "upsampler"
            if rest.startswith("conv1."):
                n = f"{side}.conv_in." + rest[6:]
            elif rest.startswith("head.0."):
                n = f"{side}.norm_out." + rest[7:]
            elif rest.startswith("head.2."):
                n = f"{side}.conv_out." + rest[7:]
            elif rest.startswith("middle."):
                _, j, tail = rest.split(".", 2)
                if j == "1":
                    n = f"{side}.mid_block.attentions.0.{tail}"
                else:
                    n = _res(f"{side}.mid_block.resnets.{int(j) // 2}.")[tail]
            elif rest.startswith(inner + "."):
                _, i, _, j, tail = rest.split(".", 4)
                if int(j) < n_res:
                    n = _res(f"{side}.{blocks}.{i}.resnets.{j}.")[tail]
                else:
                    n = f"{side}.{blocks}.{i}.{sampler}.{tail}"
        assert n is not None, k
        out[n] = v
    return out
