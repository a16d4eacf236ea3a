"""Names the parsers offer, stated here so that parsing and `--help` load neither JAX nor OpenCV.

Each table copies the module that defines it; tests/test_cli_help.py checks every one against its
source (and prints the new table where one changed).
"""

# {model: ((parameter, help, repr of the default), ...)}: tempjax.models.registry, in its order;
# shown by `tempjax predict|select --help` only (commands that run read the registry itself, so
# a new model file needs no entry here to be used).
MODELS = {'time_histogram': (('period', 'seconds of the period the bins divide (a week)', '604800.0'),
                    ('bin_width', 'seconds per bin (period must be a multiple)', '600.0')),
 'adaptive_histogram': (('period', 'seconds of the period the bins divide (a week)', '604800.0'),
                        ('depth', '2**depth base bins per period', '8'),
                        ('min_observations', 'fewest observations per half to split', '5'),
                        ('z', "z statistic above which two halves' rates differ", '3.0')),
 'static': (),
 'sum': (),
 'weighted_sum': (('w', 'weight of an incorrect match (score n+ - w n-)', '2.0'),),
 'persistence': (('lambda_l',
                  'lower rate (1/s) of the survival prior; one per feature, comma-separated',
                  '1e-07'),
                 ('lambda_u', 'upper rate (1/s) of the survival prior', '0.001'),
                 ('P_M', 'probability of missing an existing feature', '0.1'),
                 ('P_F', 'probability of detecting a gone feature', '0.05')),
 'emergence': (('P_M', 'probability of missing a present feature', '0.1'),
               ('P_F', 'probability of detecting an absent feature', '0.1')),
 'fremen': (('order', 'number of periodic components kept', '2'),
            ('max_period', 'seconds; candidate periods max_period // k', '604800'),
            ('periods', 'explicit candidate periods in seconds', 'None'),
            ('clip', 'low,high bounds of the probability', '(0.01, 0.99)')),
 'periodic': (('order', 'number of frequencies', '4'),
              ('shared', 'true: one set of frequencies per local map', 'False'),
              ('l2', 'weight of the squared coefficients', '0.5'),
              ('steps', 'most Adam steps', '150'),
              ('learning_rate', 'initial Adam step', '0.05'),
              ('tolerance', 'relative decrease that stops Adam early', '1e-06'),
              ('check_every', 'steps between the early-stop checks', '25'),
              ('newton_steps', 'Newton iterations on the coefficients', '8'),
              ('max_period', 'seconds; starting periods max_period // k', '604800')),
 'hypertime': (('periods',
                'number of strongest FreMEn periods, or comma-separated periods (s)',
                '2'),
               ('components', 'Gaussians per class and feature', '2'),
               ('iterations', 'EM iterations', '30'),
               ('shared', 'true: the periods chosen per local map', 'False'),
               ('max_period', 'seconds; candidate periods max_period // k', '604800'),
               ('regularization', "added to every covariance's diagonal", '0.1')),
 'perpetua': (('P_M', 'probability of missing a present feature', '0.1'),
              ('P_F', 'probability of detecting an absent feature', '0.1'),
              ('delta_low', 'belief at which a present feature is taken as gone', '0.05'),
              ('delta_high', 'belief at which an absent feature is taken as back', '0.95'),
              ('eps', 'share of the prior weights restored at a switch', '0.1'),
              ('num_steps', 'refinement of the switching simulation', '5'),
              ('chained', 'predict the query times of a call as one path', 'False')),
 'persistence_mixture': (('P_M', 'probability of missing a present feature', '0.1'),
                         ('P_F', 'probability of detecting an absent feature', '0.1')),
 'sliding_average': (('tau', 'time constant in seconds', '43200.0'),)}

# tempjax.vision
DETECTORS = ("orb", "sift", "fast", "gftt")
DESCRIPTORS = ("orb", "sift", "root-sift", "brief", "grief")
# tempjax.evaluation.protocols.PROTOCOLS and tempjax.evaluation.seasonal.LABELS
PROTOCOLS = ("map-session", "all-pairs", "leave-one-out")
LABELS = ("truth", "vote")
# The defaults of tempjax.datasets.simulate_route that `tempjax simulate` and `demo` expose.
ROUTE_DEFAULTS = {"num_maps": 100, "features_per_map": 100, "days": 28, "traversals_per_day": 4,
                  "start": 1711929600}
