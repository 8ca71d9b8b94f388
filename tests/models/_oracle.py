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
