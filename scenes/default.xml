<!-- lightslice-mi default scene: a room lit by a ceiling panel and a window sun. Authored for this
     project (CC0); built only from Mitsuba's analytic shapes. Parameters as in ../shared/scenes. -->
<scene version="3.0.0">
    <default name="integrator" value="lightslice"/>
    <default name="max_depth" value="8"/>
    <default name="spp" value="4"/>
    <default name="resx" value="320"/>
    <default name="resy" value="180"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="62"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, 1.3, 3.6" target="0, 0.9, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white"><rgb name="reflectance" value="0.72, 0.72, 0.70"/></bsdf>
    <bsdf type="diffuse" id="red"><rgb name="reflectance" value="0.62, 0.12, 0.10"/></bsdf>
    <bsdf type="diffuse" id="blue"><rgb name="reflectance" value="0.12, 0.22, 0.55"/></bsdf>
    <bsdf type="roughconductor" id="metal">
        <string name="material" value="Au"/>
        <float name="alpha" value="0.25"/>
    </bsdf>
    <bsdf type="roughplastic" id="plastic">
        <rgb name="diffuse_reflectance" value="0.2, 0.5, 0.25"/>
        <float name="alpha" value="0.2"/>
    </bsdf>

    <!-- room 4 x 2.6 x 5, open towards the camera -->
    <shape type="rectangle">  <!-- floor -->
        <transform name="to_world"><scale x="2" y="2.5"/><rotate x="1" angle="-90"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">  <!-- ceiling -->
        <transform name="to_world"><scale x="2" y="2.5"/><rotate x="1" angle="90"/><translate y="2.6"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">  <!-- back wall -->
        <transform name="to_world"><scale x="2" y="1.3"/><translate y="1.3" z="-2.5"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">  <!-- left wall -->
        <transform name="to_world"><scale x="2.5" y="1.3"/><rotate y="1" angle="90"/><translate x="-2" y="1.3"/></transform>
        <ref id="red"/>
    </shape>
    <!-- right wall with a window: three panels around an opening -->
    <shape type="rectangle">
        <transform name="to_world"><scale x="0.9" y="1.3"/><rotate y="1" angle="-90"/><translate x="2" y="1.3" z="-1.6"/></transform>
        <ref id="blue"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale x="1.1" y="1.3"/><rotate y="1" angle="-90"/><translate x="2" y="1.3" z="1.4"/></transform>
        <ref id="blue"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale x="0.5" y="0.55"/><rotate y="1" angle="-90"/><translate x="2" y="0.55" z="-0.2"/></transform>
        <ref id="blue"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale x="0.5" y="0.35"/><rotate y="1" angle="-90"/><translate x="2" y="2.25" z="-0.2"/></transform>
        <ref id="blue"/>
    </shape>

    <shape type="cube">
        <transform name="to_world"><scale x="0.45" y="0.7" z="0.45"/><rotate y="1" angle="25"/><translate x="-0.9" y="0.7" z="-1.2"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="0.55" y="0.45" z="-0.4"/>
        <float name="radius" value="0.45"/>
        <ref id="metal"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="-0.2" y="0.3" z="0.6"/>
        <float name="radius" value="0.3"/>
        <ref id="plastic"/>
    </shape>

    <!-- ceiling panel light -->
    <shape type="rectangle">
        <transform name="to_world"><scale x="0.5" y="0.35"/><rotate x="1" angle="90"/><translate y="2.59" z="-0.8"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.8, 0.8, 0.8"/></bsdf>
        <emitter type="area"><rgb name="radiance" value="9, 8.2, 7"/></emitter>
    </shape>
    <!-- late-afternoon sun through the window -->
    <emitter type="directional">
        <vector name="direction" x="-1" y="-0.55" z="-0.25"/>
        <rgb name="irradiance" value="6, 4.6, 3.2"/>
    </emitter>
</scene>
