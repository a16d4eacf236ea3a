float32 ratio                           #matching ratio
stroll_bearnav/FeatureArray map         #features from the current map
stroll_bearnav/FeatureArray view	#features from the current view
int32[] histogram    			#navigation histogram
int32[] mapMatchIndex			#contains indices of 'view' features corresponding to a given mapFeature
int32[] mapMatchEval			#contains information of mapFeatures - correct 1, incorrect -1, unmatched 0
int32 correct                   	#number of correct matches
int32 matches                   	#number of good matches
float32 distance                	#traveled distance
float32 diffRot                 	#difference between features
int32 mapChanges                	#number of traversals
bool updated                    	#map contains rating
