# The full model, the row every ablation of Tables 2-4 is compared with: the paper's recipe.
name: ablation_full
base: paper
summary: the full model
