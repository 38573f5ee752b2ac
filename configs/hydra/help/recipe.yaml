# --help of the recipes: only the config groups this recipe composes (ddn_rl/utils/recipe_help.py)
app_name: ${hydra.job.name}
header: |
  ${hydra.help.app_name}: a ddn_rl recipe (the docstring of recipes/${hydra.help.app_name}.py says what it does).
footer: |
  Exit status: 0 done; 1 hydra refused the command line (an unknown key or option); 2 the recipe refused
  a value or an input file (one line on stderr saying which). docs/ and README.md list every key.
  Use --hydra-help for hydra's own options.
template: |
  ${hydra.help.header}
  == Configuration groups ==
  Choose an option with group=option (* = the one this command line selects):

  ${recipe_groups:}

  == Config ==
  Override anything below with key=value (key.sub=value for nested keys):

  $CONFIG

  ${hydra.help.footer}
